"""Strong baselines, the study's rule: retrain the 95th-percentile configuration over 5 seeds.

After a sweep, the trials of an (algorithm, dataset) in the zoo are ranked by normalized score;
the trial at the 95th percentile (nearest rank) is retrained with seeds ``0..n-1`` and published
as ``seed-<k>``; ``p95`` points at ``seed-0`` and ``best`` at the top trial.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from .. import catalog, search_spaces
from ..errors import PolicyNotFound
from ..ids import format_policy_id, parse_policy_id

__all__ = ["p95_trial", "p95_config", "retrain_seed", "set_baseline_aliases", "retrain_p95", "baseline"]


def _trials(zoo: Any, algorithm: str, dataset: str) -> list[dict[str, Any]]:
    from ..registry.registry import Registry

    reg = Registry(zoo)
    rows = [r for r in _rows(reg, algorithm, dataset)
            if r["selector_kind"] == "trial" and r["normalized_score"] is not None]
    if not rows:
        raise PolicyNotFound(f"{algorithm}/{dataset}/trial-*", reg.url,
                             reason="no evaluated trials: run a sweep first")
    return rows


def _rows(reg: Any, algorithm: str, dataset: str) -> list[dict[str, Any]]:
    from ..manifest.query import filter_table

    return filter_table(reg.manifest(), algorithm=algorithm, dataset=dataset).to_pylist()


def _split(algorithm: str, action_kind: str, recorded: dict[str, Any]) -> tuple[dict, dict]:
    """Recorded hyperparameters → (study search-space parameters, fixed d3rlpy settings)."""
    names = {p["name"] for p in search_spaces.params(algorithm, action_kind)}
    return ({k: v for k, v in recorded.items() if k in names},
            {k: v for k, v in recorded.items() if k not in names})


def p95_trial(zoo: Any, algorithm: str, dataset: str) -> dict[str, Any]:
    """The manifest row of the trial at the 95th percentile of normalized score (nearest rank)."""
    rows = sorted(_trials(zoo, algorithm, dataset), key=lambda r: (r["normalized_score"], -r["trial"]))
    rank = max(1, math.ceil(0.95 * len(rows)))
    return rows[rank - 1]


def p95_config(zoo: Any, algorithm: str, dataset: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(study hyperparameters, fixed settings)`` of the p95 trial of ``algorithm`` on ``dataset``.

    Raises:
        PolicyNotFound: no evaluated trial of that pair in the zoo.
    """
    entry = catalog.get(dataset)
    row = p95_trial(zoo, algorithm, entry.dataset)
    return _split(algorithm, entry.action_space, json.loads(row["hyperparameters"]))


def retrain_seed(algorithm: str, dataset: str, seed: int, *, study: dict[str, Any],
                 fixed: dict[str, Any], steps: int | None = None, epochs: int | None = None,
                 protocol: str | None = None, zoo: Any = None, show_progress: bool = False,
                 device: str | None = "cpu", with_video: bool = False) -> str:
    """Train one seed of a fixed configuration and publish it as ``seed-<seed>`` (replacing).

    ``study``, ``fixed``: as :func:`p95_config` returns them. Returns the published id.
    """
    from .pipeline import train_and_publish

    entry = catalog.get(dataset)
    pid, _ = train_and_publish(algorithm, entry.dataset, hyperparameters=study,
                               d3rlpy_kwargs=fixed or None, steps=steps, epochs=epochs, seed=seed,
                               protocol=protocol, zoo=zoo,
                               policy_id=format_policy_id(algorithm, entry.dataset, f"seed-{seed}"),
                               overwrite=True, show_progress=show_progress, device=device,
                               with_video=with_video)
    return pid


def set_baseline_aliases(zoo: Any, algorithm: str, dataset: str, seed0: str) -> None:
    """``p95`` → ``seed0`` (the p95 configuration's seed 0); ``best`` → the top trial."""
    from ..registry.publish import set_alias

    set_alias(zoo, seed0, "p95")
    entry = catalog.get(dataset)
    best = max(_trials(zoo, algorithm, entry.dataset), key=lambda r: (r["normalized_score"], -r["trial"]))
    set_alias(zoo, best["policy_id"], "best")


def retrain_p95(algorithm: str, dataset: str, *, seeds: int = 5, steps: int | None = None,
                epochs: int | None = None, protocol: str | None = None, zoo: Any = None,
                show_progress: bool = True, device: str | None = "cpu",
                with_video: bool = False) -> list[str]:
    """Retrain the p95 configuration over ``seeds`` seeds; publish ``seed-<k>``, set aliases.

    ``device``: where each seed trains (``cpu``, ``cuda``, ``cuda:N``, ``auto``), checked first.
    ``with_video``: each seed's artifact gets a short ``preview.mp4`` of its first protocol
    episode.

    Returns:
        The published ``seed-<k>`` ids.
    """
    from ..devices import resolve_device

    device = resolve_device(device)
    study, fixed = p95_config(zoo, algorithm, dataset)
    ids = [retrain_seed(algorithm, dataset, k, study=study, fixed=fixed, steps=steps, epochs=epochs,
                        protocol=protocol, zoo=zoo, show_progress=show_progress, device=device,
                        with_video=with_video)
           for k in range(seeds)]
    set_baseline_aliases(zoo, algorithm, dataset, ids[0])
    return ids


def baseline(target: str, zoo: Any = None) -> dict[str, Any]:
    """The strong baseline of ``<algorithm>/<dataset>``: its configuration, scores, how to use it.

    Raises:
        InvalidPolicyId: malformed target; PolicyNotFound: no p95 baseline published.
    """
    from ..registry.registry import Registry

    pid = parse_policy_id(f"{target.rstrip('/')}/p95" if target.count("/") == 1 else target)
    reg = Registry(zoo)
    p95 = reg.resolve(format_policy_id(pid.algorithm, pid.dataset, "p95"))
    seeds = [r for r in _rows(reg, pid.algorithm, pid.dataset) if r["selector_kind"] == "seed"]
    scores = [r["normalized_score"] for r in seeds if r["normalized_score"] is not None]
    study, fixed = _split(pid.algorithm, catalog.get(pid.dataset).action_space,
                          json.loads(p95["hyperparameters"]))
    extra = " ".join(f"--{k.replace('_', '-')} {v}" for k, v in fixed.items()
                     if k in ("batch_size", "model", "schedule") and isinstance(v, (int, str)))
    return {
        "baseline": f"{pid.algorithm}/{pid.dataset}/p95",
        "policy_id": p95["policy_id"],
        "hyperparameters": json.loads(p95["hyperparameters"]),
        "seed_policies": [r["policy_id"] for r in seeds],
        "seed_scores": scores,
        "score_mean": float(np.mean(scores)) if scores else None,
        "score_std": float(np.std(scores)) if scores else None,
        "load": f'jumpstart_zoo.load("{pid.algorithm}/{pid.dataset}/p95")',
        "retrain": (f"jumpstart-zoo train --algorithm {pid.algorithm} --dataset {pid.dataset} "
                    f"--trial-params '{json.dumps(study)}' --seed 0 {extra}").strip(),
    }


