"""Minari's reference-score normalization, computed in the env those scores were made for.

A Minari dataset's ``ref_min_score``/``ref_max_score`` were measured in its ``eval_env_spec``
(or, when it stores none, its ``env_spec``) at that spec's own time limit. An evaluation under
a protocol may run elsewhere: the collection env, a protocol time limit (PointMaze: 10,000
steps under ``jumpstart-study``). Normalizing those returns with Minari's scores would mix two
envs. So :func:`minari_score` builds the reference env (the protocol with ``env="eval"`` and no
time-limit overrides), reuses the evaluation's returns when it is the very env evaluated, and
otherwise runs the protocol's episodes again there, unlogged, with the same seeds and selection
rule. The label says which env and which returns.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from .envs import EnvInfo, env_info, make_env_fn
from .errors import EnvMismatchError
from .protocol import Protocol
from .references import normalized_score
from .runner import run_episodes

__all__ = ["minari_score", "reference_protocol"]


def reference_protocol(protocol: Protocol) -> Protocol:
    """The protocol whose env Minari's reference scores belong to: ``eval``, its own limit."""
    return dataclasses.replace(protocol, env="eval", max_episode_steps=None, time_limits={})


def minari_score(info: EnvInfo, protocol: Protocol, dataset: Any, evaluated_mean: float, *,
                 run: Callable[[EnvInfo], list[float]]) -> tuple[float | None, dict[str, Any] | None]:
    """Minari's normalized score of the policy and the label of the env it was computed in.

    Args:
        info: the env the evaluation ran on.
        protocol: the evaluation's protocol.
        dataset: the open Minari dataset.
        evaluated_mean: mean return of the evaluation (used when the reference env is ``info``'s).
        run: ``run(reference_info) -> returns`` runs the protocol's episodes there (unlogged).

    Returns:
        ``(score, label)``; ``(None, None)`` when the dataset has no reference scores;
        ``(None, {"spec", "error"})`` when its reference env cannot be rebuilt here. The label:
        ``spec`` (``"eval_env_spec"`` or ``"env_spec"`` when the dataset stores no eval spec),
        ``env_id``, ``max_episode_steps``, ``returns`` (``"this evaluation's"`` or
        ``"a second run of the protocol's episodes"``) and ``return_mean``.
    """
    meta = info.dataset_meta
    low, high = meta.get("ref_min_score"), meta.get("ref_max_score")
    if low is None or high is None:
        return None, None
    spec = "eval_env_spec" if meta.get("eval_env_spec") else "env_spec"
    try:
        ref_info = env_info(info.dataset, reference_protocol(protocol), dataset)
    except EnvMismatchError as exc:
        return None, {"spec": spec, "error": str(exc)[:300]}
    if ref_info.spec_json == info.spec_json:
        mean, which = evaluated_mean, "this evaluation's"
    else:
        mean, which = float(np.mean(run(ref_info))), "a second run of the protocol's episodes"
    label = {"spec": spec, "env_id": ref_info.env_id, "max_episode_steps": ref_info.max_episode_steps,
             "returns": which, "return_mean": mean}
    return normalized_score(mean, low, high), label


def rerun(act: Callable[..., np.ndarray], reset: Callable[[Any], None], recipe: Any,
          protocol: Protocol, base_seed: int, num_envs: int) -> Callable[[EnvInfo], list[float]]:
    """The ``run`` argument of :func:`minari_score`: the protocol's episodes on another env."""

    def run(ref_info: EnvInfo) -> list[float]:
        stats = run_episodes(act, reset, make_env_fn(ref_info), recipe, episodes=protocol.episodes,
                             seed=base_seed, num_envs=num_envs, row_seeds=True,
                             selection=protocol.episode_selection)
        return [e.episode_return for e in stats.episodes]

    return run
