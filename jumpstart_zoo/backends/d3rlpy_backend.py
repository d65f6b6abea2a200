"""The d3rlpy backend: BC, BCP, BCQ, CQL, DT, IQL, ReBRAC and the discrete variants.

Export walks the algorithm's checkpointable modules (``impl.modules``), keeps every
``nn.Module`` (optimizer state is not part of a policy artifact) and flattens
them to ``"<module>.<param>"`` tensors. The rebuild config is d3rlpy's own
``LearnableConfigWithShape`` JSON (which also carries fitted observation/action/reward scaler
statistics). Loading deserializes that JSON, creates the impl and loads the tensors strictly:
no ``torch.load``, no pickle.
"""

from __future__ import annotations

import json
from typing import Any

from ..errors import ArtifactError, UnknownAlgorithm
from ..policy import Policy
from .base import Backend, Exported
from .shape_check import check_planned_shapes

__all__ = ["D3RLPY_CONFIG_TYPES", "D3rlpyBackend", "d3rlpy_config_class", "d3rlpy_config_type"]

#: (study algorithm, action-space kind) -> d3rlpy config type name.
D3RLPY_CONFIG_TYPES: dict[tuple[str, str], str] = {
    ("bc", "continuous"): "bc",
    ("bcp", "continuous"): "bc",
    ("bcq", "continuous"): "bcq",
    ("cql", "continuous"): "cql",
    ("dt", "continuous"): "decision_transformer",
    ("iql", "continuous"): "iql",
    ("rebrac", "continuous"): "rebrac",
    ("bc", "discrete"): "discrete_bc",
    ("bcp", "discrete"): "discrete_bc",
    ("bcq", "discrete"): "discrete_bcq",
    ("cql", "discrete"): "discrete_cql",
    ("dt", "discrete"): "discrete_decision_transformer",
}
_TRANSFORMER_TYPES = {"decision_transformer", "discrete_decision_transformer"}


def d3rlpy_config_type(algorithm: str, action_kind: str) -> str:
    """The d3rlpy config type that implements a study algorithm for an action-space kind.

    Raises:
        UnknownAlgorithm: d3rlpy does not serve this (algorithm, action kind) pair, e.g.
            IQL on discrete actions.
    """
    key = (algorithm, action_kind)
    if key not in D3RLPY_CONFIG_TYPES:
        valid = sorted(a for a, k in D3RLPY_CONFIG_TYPES if k == action_kind)
        raise UnknownAlgorithm(algorithm, valid,
                               reason=f"d3rlpy has no {action_kind}-action variant of")
    return D3RLPY_CONFIG_TYPES[key]


def d3rlpy_config_class(config_type: str) -> Any:
    """The d3rlpy config class of a d3rlpy config type name (``"iql"``, ``"discrete_bc"``, ...)."""
    import d3rlpy

    classes = {
        "bc": d3rlpy.algos.BCConfig, "bcq": d3rlpy.algos.BCQConfig, "cql": d3rlpy.algos.CQLConfig,
        "decision_transformer": d3rlpy.algos.DecisionTransformerConfig,
        "iql": d3rlpy.algos.IQLConfig, "rebrac": d3rlpy.algos.ReBRACConfig,
        "discrete_bc": d3rlpy.algos.DiscreteBCConfig, "discrete_bcq": d3rlpy.algos.DiscreteBCQConfig,
        "discrete_cql": d3rlpy.algos.DiscreteCQLConfig,
        "discrete_decision_transformer": d3rlpy.algos.DiscreteDecisionTransformerConfig,
    }
    return classes[config_type]


def _action_kind(space: dict[str, Any]) -> str:
    return "discrete" if space["type"] == "discrete" else "continuous"


class D3rlpyBackend(Backend):
    """Backend for d3rlpy ``LearnableBase`` algorithms."""

    name = "d3rlpy"

    def export(self, trained: Any, *, algorithm: str, action_space: dict[str, Any],
               inference: dict[str, Any] | None = None) -> Exported:
        """Flatten a trained d3rlpy algorithm (see module docstring).

        Args:
            trained: a d3rlpy algorithm whose impl is built (trained or at least ``create_impl``'d).
            algorithm: the study algorithm it implements (``bcp`` exports a BC).
            action_space: the env's action space document.
            inference: extra inference settings; DT requires ``target_return``.

        Raises:
            UnknownAlgorithm: the d3rlpy config type does not implement ``algorithm``.
            ArtifactError: the impl is not built, or DT has no target return.
        """
        import torch
        from d3rlpy.base import LearnableBase, LearnableConfigWithShape

        if not isinstance(trained, LearnableBase):
            raise UnknownAlgorithm(type(trained).__name__, ["a d3rlpy algorithm"],
                                   reason="the d3rlpy backend cannot export")
        if trained.impl is None:
            raise ArtifactError(repr(trained), "the algorithm has no impl yet: fit it (or call "
                                               "create_impl) before exporting")
        expected = d3rlpy_config_type(algorithm, _action_kind(action_space))
        actual = trained.config.get_type()
        if actual != expected:
            raise UnknownAlgorithm(actual, [expected],
                                   reason=f"study algorithm '{algorithm}' is d3rlpy '{expected}', not")
        tensors: dict[str, torch.Tensor] = {}
        # d3rlpy's checkpointable objects are nn.Modules (learnable scalars such as CQL's
        # log_temp are d3rlpy Parameter modules) and optimizer wrappers, which are skipped.
        for key, obj in trained.impl.modules.create_checkpointer("cpu:0").modules.items():
            if isinstance(obj, torch.nn.Module):
                for name, t in obj.state_dict().items():
                    tensors[f"{key}.{name}"] = t.detach().cpu()  # a GPU run exports CPU tensors
        shape_cfg = LearnableConfigWithShape(observation_shape=trained.impl.observation_shape,
                                             action_size=trained.impl.action_size,
                                             config=trained.config)
        inference = dict(inference or {})
        if actual in _TRANSFORMER_TYPES:
            if "target_return" not in inference:
                raise ArtifactError(repr(trained), "a Decision Transformer artifact needs "
                                                   "inference={'target_return': R}")
            inference.setdefault("action_sampler", "greedy" if actual.startswith("discrete")
                                 else "identity")
        obs_shape = trained.impl.observation_shape
        if isinstance(obs_shape[0], (list, tuple)):
            raise ArtifactError(repr(trained), "tuple observations are not supported; flatten "
                                               "them with a preprocessing recipe")
        return Exported(tensors=tensors, backend_config=json.loads(shape_cfg.serialize()),
                        observation_shape=[int(d) for d in obs_shape],
                        action_space=dict(action_space), inference=inference)

    def _planned(self, config: dict[str, Any], tensors: dict[str, Any]) -> tuple[Any, str]:
        """Deserialize the backend config and check its modules, built on ``meta``, against the tensors."""
        import torch
        from d3rlpy.base import LearnableConfigWithShape

        where = f"config.json ({config['algorithm']})"
        bc = config["backend_config"]
        expected = d3rlpy_config_type(config["algorithm"], _action_kind(config["action_space"]))
        try:
            ctype = bc["config"]["type"]
        except (KeyError, TypeError):
            raise ArtifactError(where, "backend_config is not a d3rlpy LearnableConfigWithShape") from None
        if ctype != expected:
            raise ArtifactError(where, f"backend_config is d3rlpy '{ctype}', but algorithm "
                                       f"'{config['algorithm']}' needs '{expected}'")
        if list(bc.get("observation_shape", [])) != list(config["observation_shape"]):
            raise ArtifactError(where, "backend_config observation_shape "
                                       f"{bc.get('observation_shape')} != {config['observation_shape']}")
        from ..train.schedules import register_d3rlpy_factories

        register_d3rlpy_factories()  # configs trained under our LR schedules name their factories
        try:
            shaped = LearnableConfigWithShape.deserialize(json.dumps(bc))
            with torch.device("meta"):  # d3rlpy builds modules, then moves them: build on meta
                planned = shaped.create(device="meta")
            assert planned.impl is not None
            check_planned_shapes(planned.impl.modules.create_checkpointer("meta").modules,
                                 tensors, where)
        except ArtifactError:
            raise
        except Exception as exc:  # d3rlpy raises assorted errors on bad configs
            raise ArtifactError(where, f"d3rlpy cannot rebuild backend_config: "
                                       f"{type(exc).__name__}: {str(exc)[:300]}") from None
        return shaped, where

    def check_shapes(self, config: dict[str, Any], tensors: dict[str, Any]) -> None:
        """Refuse a config whose modules' names and shapes differ from ``tensors`` (meta: no memory)."""
        self._planned(config, tensors)

    def build(self, config: dict[str, Any], tensors: dict[str, Any], *,
              device: str = "cpu:0") -> Any:
        """Rebuild a d3rlpy algorithm from config.json and load its tensors strictly.

        Raises:
            ArtifactError: the backend config does not deserialize, names another algorithm,
                disagrees with the artifact's shapes, or the tensors do not fit the modules.
        """
        import torch

        shaped, where = self._planned(config, tensors)
        try:
            algo = shaped.create(device=device)
        except Exception as exc:  # d3rlpy raises assorted errors on bad configs
            raise ArtifactError(where, f"d3rlpy cannot rebuild backend_config: "
                                       f"{type(exc).__name__}: {str(exc)[:300]}") from None
        assert algo.impl is not None
        used: set[str] = set()
        for key, obj in algo.impl.modules.create_checkpointer(device).modules.items():
            if isinstance(obj, torch.nn.Module):
                prefix = f"{key}."
                state = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
                try:
                    obj.load_state_dict(state, strict=True)
                except RuntimeError as exc:
                    raise ArtifactError(where, f"weights do not fit module '{key}': {exc}") from None
                used.update(prefix + k for k in state)
        unexpected = sorted(set(tensors) - used)
        if unexpected:
            raise ArtifactError(where, f"model.safetensors has tensors no module uses: {unexpected[:5]}")
        algo.impl.modules.set_eval()
        return algo

    def policy(self, module: Any, config: dict[str, Any], *, policy_id: str | None = None,
               files: dict[str, str] | None = None) -> Policy:
        """Wrap a d3rlpy algorithm: transformers get the batched stateful DT policy."""
        from .d3rlpy_policy import D3rlpyPolicy, DecisionTransformerPolicy

        if module.config.get_type() in _TRANSFORMER_TYPES:
            return DecisionTransformerPolicy(module, config, policy_id=policy_id, files=files)
        return D3rlpyPolicy(module, config, policy_id=policy_id, files=files)
