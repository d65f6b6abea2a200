"""Render a policy's model card (``README.md``) from ``model_cards/policy.md.j2``.

The card opens with Hugging Face YAML front matter: ``library_name``, ``tags``,
``datasets: [<minari id>]`` and, once the policy is evaluated, a ``model-index`` carrying the
normalized score, so it parses with ``huggingface_hub.ModelCard`` and shows on the Hub.
"""

from __future__ import annotations

import functools
from typing import Any

import yaml

from .. import catalog
from .._resources import model_cards_dir

__all__ = ["ALGORITHM_NAMES", "front_matter", "render_card"]

#: Display names, as the paper writes them.
ALGORITHM_NAMES = {"bc": "BC", "bcp": "BCP", "bcq": "BCQ", "cql": "CQL", "dt": "DT", "iql": "IQL",
                   "rebrac": "ReBRAC", "act": "ACT", "vqbet": "VQ-BeT", "diffusion": "Diffusion Policy"}


@functools.lru_cache(maxsize=1)
def _template() -> Any:
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(model_cards_dir())),
                             autoescape=False, keep_trailing_newline=True,
                             undefined=jinja2.StrictUndefined)
    return env.get_template("policy.md.j2")


def front_matter(policy_id: str, config: dict[str, Any], provenance: dict[str, Any]) -> dict[str, Any]:
    """The card's YAML metadata as a dict (HF model-card fields)."""
    entry = catalog.get(provenance["dataset"]["name"])
    algorithm = config["algorithm"]
    meta: dict[str, Any] = {
        "library_name": "jumpstart-zoo",
        "license": "mit",
        "tags": ["reinforcement-learning", "offline-reinforcement-learning", "jumpstart-zoo",
                 config["backend"], algorithm, entry.collection.lower()],
        "datasets": [entry.minari_id],
    }
    ev = provenance.get("evaluation")
    if ev and ev.get("normalized_score") is not None:
        meta["model-index"] = [{
            "name": policy_id,
            "results": [{
                "task": {"type": "reinforcement-learning", "name": "Offline reinforcement learning"},
                "dataset": {"type": entry.minari_id, "name": entry.dataset},
                "metrics": [
                    {"type": "normalized_score", "name": "Normalized score",
                     "value": round(float(ev["normalized_score"]), 6)},
                ] + ([{"type": "mean_reward", "name": "Mean episode return",
                       "value": round(float(ev["return_mean"]), 6)}]
                     if ev.get("return_mean") is not None else []),
            }],
        }]
    return meta


def render_card(policy_id: str, config: dict[str, Any], provenance: dict[str, Any],
                video: str | None = None) -> str:
    """The full README.md text of a published policy.

    ``video``: a link to a rollout video of the policy (e.g.
    :func:`jumpstart_zoo.paths.video_link`), shown under the evaluation when given.
    """
    entry = catalog.get(provenance["dataset"]["name"])
    ev = provenance.get("evaluation")
    evaluation = None
    if ev and ev.get("normalized_score") is not None:
        evaluation = {"protocol_id": ev.get("protocol_id", "?"),
                      "n_episodes": len(ev.get("returns", [])) or ev.get("n_episodes", "?"),
                      "normalized_score": float(ev["normalized_score"]),
                      "return_mean": ev.get("return_mean"),
                      "return_std": ev.get("return_std")}
    return _template().render(
        front_matter=yaml.safe_dump(front_matter(policy_id, config, provenance), sort_keys=False),
        policy_id=policy_id,
        algorithm_display=ALGORITHM_NAMES.get(config["algorithm"], config["algorithm"]),
        minari_id=entry.minari_id,
        collection=entry.collection,
        expert_source=entry.expert_source,
        obs_shape=", ".join(str(d) for d in config["observation_shape"]),
        evaluation=evaluation,
        backend=config["backend"],
        seed=provenance.get("seed"),
        trial=provenance.get("trial"),
        search=provenance.get("search"),
        gradient_steps=provenance.get("gradient_steps"),
        dataset_sha256=provenance["dataset"].get("sha256"),
        code_commit=provenance.get("code_commit"),
        hyperparameters=config["hyperparameters"],
        libraries=provenance.get("libraries", {}),
        video=video,
    )
