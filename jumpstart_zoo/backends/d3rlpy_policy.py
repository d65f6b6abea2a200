"""Policies over d3rlpy algorithms: Q-learning-style ones and the batched stateful DT."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from ..policy import Policy

__all__ = ["D3rlpyPolicy", "DecisionTransformerPolicy"]


def _as_input(obs: np.ndarray) -> np.ndarray:
    """d3rlpy input dtype: images stay uint8 (the encoder scales them), the rest float32."""
    return obs if obs.dtype == np.uint8 else obs.astype(np.float32, copy=False)


#: d3rlpy implementation classes whose ``inner_sample_action`` returns the greedy action
#: (d3rlpy 2.8: BC and BCP, BCQ, DQN-based ones like discrete CQL, DDPG/TD3-based ones like
#: ReBRAC, PLAS): their ``sample_action`` equals ``predict``.
_GREEDY_SAMPLERS = frozenset({"BCBaseImpl", "BCQImpl", "DQNImpl", "DDPGImpl", "PLASImpl",
                              "PLASWithPerturbationImpl"})


def _sampler_owner(impl: Any) -> str:
    """Name of the class in ``impl``'s MRO that defines ``inner_sample_action``."""
    for cls in type(impl).__mro__:
        if "inner_sample_action" in vars(cls):
            return cls.__name__
    return type(impl).__name__


class D3rlpyPolicy(Policy):
    """A stateless d3rlpy policy: ``predict`` (greedy) or ``sample_action`` (stochastic).

    ``deterministic=False`` runs d3rlpy's own ``sample_action`` one row at a time, each under a
    torch seed drawn from that row's generator (:class:`~jumpstart_zoo.policy.RowGenerators`),
    inside ``torch.random.fork_rng`` so torch's global RNG is left as it was. A row without a
    generator (a finished slot) gets ``predict``. Algorithms whose sampler is the greedy action
    (:data:`_GREEDY_SAMPLERS`) have no stochastic mode and always ``predict``.
    """

    def __init__(self, algo: Any, config: dict[str, Any], *, policy_id: str | None = None,
                 files: dict[str, str] | None = None):
        super().__init__(config, policy_id=policy_id, files=files)
        self._algo = algo
        self._sampler = _sampler_owner(algo.impl)

    @property
    def stochastic_mode(self) -> str | None:
        """``sample_action`` of d3rlpy's sampler class, or None for a greedy sampler."""
        if self._sampler in _GREEDY_SAMPLERS:
            return None
        return f"d3rlpy {self._sampler}.sample_action, per episode generator"

    @property
    def no_stochastic_reason(self) -> str:
        """Names d3rlpy's class whose ``sample_action`` is ``predict``."""
        return f"d3rlpy's {self._sampler} samples the greedy action (sample_action == predict)"

    def _act(self, obs: np.ndarray, rewards: np.ndarray | None, deterministic: bool) -> np.ndarray:
        x = _as_input(obs)
        if deterministic or self.stochastic_mode is None:
            out = self._algo.predict(x)
        else:
            out = self._sample_rows(x)
        return out.astype(np.int64) if self.is_discrete else out.astype(np.float32, copy=False)

    def _sample_rows(self, x: np.ndarray) -> np.ndarray:
        """``sample_action`` row by row, row ``j`` seeded from its generator (``(B, ...)``)."""
        import torch

        device = torch.device(str(self._algo.impl.device))
        cuda = [device.index or 0] if device.type == "cuda" else []
        rows = []
        for j, gen in enumerate(self._rng.current()):
            if gen is None:
                rows.append(self._algo.predict(x[j:j + 1]))
                continue
            seed = int(torch.randint(0, 2**62, (), generator=gen))
            with torch.random.fork_rng(devices=cuda):
                torch.default_generator.manual_seed(seed)
                if cuda:
                    with torch.cuda.device(cuda[0]):
                        torch.cuda.manual_seed(seed)
                rows.append(self._algo.sample_action(x[j:j + 1]))
        return np.concatenate(rows)

    def to_d3rlpy(self) -> Any:
        """The d3rlpy algorithm itself (same object: fine-tuning changes this policy too)."""
        return self._algo


class _History:
    """One row's context, as d3rlpy's ``StatefulTransformerWrapper`` keeps it.

    The wrapper also keeps past rewards, which its transformer never reads; they are left out.
    """

    def __init__(self, context_size: int, target_return: float, pad_action: Any):
        self.pad_action = pad_action
        self.target_return = target_return
        self.observations: deque[np.ndarray] = deque(maxlen=context_size)
        self.actions: deque[Any] = deque([pad_action], maxlen=context_size)
        self.returns_to_go: deque[float] = deque(maxlen=context_size)
        self.timesteps: deque[int] = deque(maxlen=context_size)
        self.timestep = 1
        self.return_rest = target_return

    def reset(self) -> None:
        self.observations.clear()
        self.actions.clear()
        self.returns_to_go.clear()
        self.timesteps.clear()
        self.actions.append(self.pad_action)
        self.timestep = 1
        self.return_rest = self.target_return


class DecisionTransformerPolicy(Policy):
    """Decision Transformer over a batch of episodes, each row with its own context.

    Each row reproduces d3rlpy's ``StatefulTransformerWrapper`` (same context update, same
    returns-to-go bookkeeping, same padding), but all rows go through the transformer in one
    forward pass. The target return comes from ``config["inference"]["target_return"]``.
    Pass ``rewards`` (the reward received on arriving at each observation; 0 after a reset)
    to every ``act`` call. ``deterministic=False`` (discrete actions only) samples each row's
    action from the softmax of its logits with that row's generator.
    """

    stateful = True

    def __init__(self, algo: Any, config: dict[str, Any], *, policy_id: str | None = None,
                 files: dict[str, str] | None = None):
        super().__init__(config, policy_id=policy_id, files=files)
        self._algo = algo
        inference = config["inference"]
        self.target_return = float(inference["target_return"])
        self.action_sampler = str(inference.get("action_sampler", "identity"))
        self._context = int(algo.config.context_size)
        self._max_timestep = int(algo.config.max_timestep)
        self._pad: Any = 0 if self.is_discrete else np.zeros(algo.impl.action_size, dtype=np.float32)
        self._rows: list[_History] = []

    @property
    def stochastic_mode(self) -> str | None:
        """Discrete actions: a softmax sample of the action logits; continuous ones: None."""
        return "softmax over the action logits, per episode generator" if self.is_discrete else None

    @property
    def no_stochastic_reason(self) -> str:
        """Continuous DT outputs one action, not a distribution."""
        return "d3rlpy's continuous Decision Transformer outputs one action, not a distribution"

    def reset(self, mask: Any = None) -> None:
        """Clear the context of all rows, or of the rows where ``mask`` is True."""
        super().reset(mask)
        if mask is None:
            self._rows = []
            return
        for i, flag in enumerate(np.asarray(mask, dtype=bool).reshape(-1)):
            if flag and i < len(self._rows):
                self._rows[i].reset()

    def _ensure_rows(self, batch: int) -> None:
        if len(self._rows) not in (0, batch):
            from ..errors import SpaceMismatchError

            raise SpaceMismatchError(len(self._rows), batch,
                                     "batch size changed mid-episode; call reset() first")
        if not self._rows:
            self._rows = [_History(self._context, self.target_return, self._pad)
                          for _ in range(batch)]

    def _context_batch(self) -> list[np.ndarray]:
        """Every row's context, left-zero-padded to the context size, stacked on axis 0.

        Mirrors ``TorchTransformerInput.from_numpy`` (same padding, same masks) in numpy, so
        the whole batch is converted to torch once instead of once per row.
        """
        k = self._context
        out: list[list[np.ndarray]] = [[], [], [], [], []]
        for row in self._rows:
            length = len(row.observations)
            parts = (np.array(row.observations), np.array(row.actions),
                     np.array(row.returns_to_go).reshape((-1, 1)), np.array(row.timesteps),
                     np.ones(length, dtype=np.float32))
            for j, arr in enumerate(parts):
                padded = np.zeros((k, *arr.shape[1:]), dtype=arr.dtype)
                padded[k - length:] = arr
                out[j].append(padded)
        return [np.stack(parts) for parts in out]

    def _act(self, obs: np.ndarray, rewards: np.ndarray | None, deterministic: bool) -> np.ndarray:
        import torch
        from d3rlpy.torch_utility import convert_to_torch

        batch = obs.shape[0]
        self._ensure_rows(batch)
        r = np.zeros(batch) if rewards is None else rewards
        cfg = self._algo.config
        device = self._algo.impl.device
        for i, row in enumerate(self._rows):
            reward = float(r[i])
            row.observations.append(_as_input(obs[i]))
            row.returns_to_go.append(row.return_rest - reward)
            row.timesteps.append(row.timestep)
        np_obs, np_actions, np_rtg, np_timesteps, np_masks = self._context_batch()
        t_obs = convert_to_torch(np_obs, device)
        t_actions = convert_to_torch(np_actions, device)
        t_rtg = convert_to_torch(np_rtg, device)
        t_timesteps = convert_to_torch(np_timesteps, device).long()
        t_masks = convert_to_torch(np_masks, device)
        if cfg.observation_scaler:
            t_obs = cfg.observation_scaler.transform(t_obs)
        if cfg.action_scaler:
            t_actions = cfg.action_scaler.transform(t_actions)
        if cfg.reward_scaler:
            t_rtg = cfg.reward_scaler.transform(t_rtg)
        impl = self._algo.impl
        impl.modules.set_eval()
        with torch.no_grad():
            out = impl.modules.transformer(t_obs, t_actions, t_rtg, t_timesteps, 1 - t_masks)
            if self.is_discrete:
                logits = out[1][:, -1].cpu().numpy()
                actions: np.ndarray = logits.argmax(axis=1).astype(np.int64)
                if not deterministic:
                    probs = torch.softmax(torch.as_tensor(logits, dtype=torch.float64), dim=1)
                    for j, gen in enumerate(self._rng.current()):
                        if gen is not None:  # finished slots keep argmax: nothing drawn
                            actions[j] = int(torch.multinomial(probs[j], 1, generator=gen))
            else:
                a = out[:, -1]
                if cfg.action_scaler:
                    a = cfg.action_scaler.reverse_transform(a)
                actions = a.cpu().numpy().astype(np.float32)
        for i, row in enumerate(self._rows):
            row.actions[-1] = int(actions[i]) if self.is_discrete else actions[i]
            row.actions.append(row.pad_action)
            row.timestep = min(row.timestep + 1, self._max_timestep)
            row.return_rest -= float(r[i])
        return actions

    def to_d3rlpy(self) -> Any:
        """The d3rlpy Decision Transformer itself."""
        return self._algo
