"""Rebuild the exact environment a dataset was recorded on, from its Minari metadata.

The env is the one registered here under the id of the dataset's stored spec (``env_spec`` for
the protocol's ``collection`` choice, ``eval_env_spec`` for ``eval``), with only the stored
fields :mod:`eval_harness.spec_allowlist` allows (maze maps, time limit, ...): the stored spec is
data and never chooses code — a differing entry point or a kwarg or wrapper outside the
allow-list raises ``UnsafeEnvSpecError``. What Minari does not store is added from
a per-collection table (:data:`COLLECTION_ENV_RECIPES`): Atari data was recorded on raw
``ALE/<Game>-v5`` with ``repeat_action_probability=0`` and ``max_episode_steps=27000``. A recipe
value only fills a field the stored spec does not carry — what the dataset recorded is never
overwritten — and each fill that differs from the registered default is logged once and listed
in :attr:`EnvInfo.spec_fills`. The protocol's ``time_limits`` (per env family) and
``max_episode_steps`` then replace the time limit.
Observation preprocessing (grayscale/resize/stack, dict flattening) is the policy's recipe from
its config.json, applied by the runner — the same code training used.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from jumpstart_zoo import catalog
from jumpstart_zoo.env_packages import register_env_packages

from .errors import EnvMismatchError, UnsafeEnvSpecError
from .protocol import Protocol
from .requirements import requirement_mismatches, warn_mismatches, warn_once
from .spec_allowlist import build_env, sanitize_spec

__all__ = ["COLLECTION_ENV_RECIPES", "EnvInfo", "register_env_packages", "env_info", "make_env_fn"]

#: What Minari's stored spec does not carry, per domain (catalog ``domain``): env kwargs and
#: time limit.
COLLECTION_ENV_RECIPES: dict[str, dict[str, Any]] = {
    "Atari": {"kwargs": {"repeat_action_probability": 0.0}, "max_episode_steps": 27000},
}

#: PointMaze data is collected as one continuing task (a time limit of about a million steps);
#: evaluating on that spec would never end an episode. The recipe's limit per maze is D4RL's
#: maze2d evaluation timeout (umaze 300, medium 600, large 800 steps; open: 300, as umaze).
#: It applies when the stored spec's limit is missing or longer than
#: :data:`POINTMAZE_CONTINUING_LIMIT`.
POINTMAZE_TIME_LIMITS = {"UMaze": 300, "Medium": 600, "Large": 800, "Open": 300}
POINTMAZE_CONTINUING_LIMIT = 10_000


def _pointmaze_limit(env_id: str) -> int | None:
    """The recipe's episode limit for a PointMaze env id (``PointMaze_UMazeDense-v3`` → 300)."""
    name = env_id.split("-")[0].removeprefix("PointMaze_").removesuffix("Dense")
    for maze, limit in POINTMAZE_TIME_LIMITS.items():
        if name.startswith(maze):
            return limit
    return None


@dataclass
class EnvInfo:
    """The env an evaluation runs on, and how it relates to the dataset's records.

    Attributes:
        dataset: catalog short name.
        choice: ``collection`` or ``eval``.
        spec_json: the Gymnasium spec JSON actually used (after the collection recipe).
        env_id: its id.
        max_episode_steps: the time limit in force.
        requirement_mismatches: recorded vs installed versions
            (:func:`~eval_harness.requirements.requirement_mismatches`: ``package``,
            ``recorded``, ``installed``, ``source``, ``finding``).
        dataset_meta: the dataset's Minari metadata (env specs, reference scores, ...).
        domain: the env family (catalog ``domain``).
        spec_fills: fields the collection recipe filled because the stored spec lacked them:
            ``{"field", "value", "registered_default"}``.
        recorded_max_episode_steps: the time limit of the env the data was recorded in (the
            stored ``env_spec``'s ``max_episode_steps``; None when it has none): the horizon of
            the dataset's own episode returns.
    """

    dataset: str
    choice: str
    spec_json: str
    env_id: str
    max_episode_steps: int | None
    requirement_mismatches: list[dict[str, Any]] = field(default_factory=list)
    dataset_meta: dict[str, Any] = field(default_factory=dict)
    domain: str = ""
    spec_fills: list[dict[str, Any]] = field(default_factory=list)
    recorded_max_episode_steps: int | None = None


def _recorded_limit(meta: dict[str, Any]) -> int | None:
    """The stored collection spec's ``max_episode_steps`` (a positive integer), else None."""
    try:
        value = json.loads(meta.get("env_spec") or "{}").get("max_episode_steps")
    except (TypeError, ValueError, AttributeError):
        return None
    return value if isinstance(value, int) and not isinstance(value, bool) and value > 0 else None


def _check_dataset_meta(minari_id: str, meta: dict[str, Any]) -> None:
    """The metadata fields the harness computes with, type-checked before anything runs.

    Raises:
        DatasetError: ``ref_min_score``/``ref_max_score`` not a finite number or null, or
            ``requirements`` not a list of strings (names the field and its value).
    """
    import math

    from jumpstart_zoo.datasets.minari_io import minari_root
    from jumpstart_zoo.errors import DatasetError

    def bad(name: str, expected: str) -> DatasetError:
        where = str(minari_root() / minari_id / "data" / "metadata.json")
        shown = repr(meta[name])
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        return DatasetError(minari_id, where, f"metadata field '{name}' = {shown} is not {expected}")

    for name in ("ref_min_score", "ref_max_score"):
        v = meta.get(name)
        if v is None:
            continue
        try:
            ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(float(v))
        except OverflowError:
            ok = False
        if not ok:
            raise bad(name, "a finite number or null")
    reqs = meta.get("requirements")
    if reqs is not None and (not isinstance(reqs, list) or not all(isinstance(r, str) for r in reqs)):
        raise bad("requirements", "a list of strings")


def env_info(dataset_name: str, protocol: Protocol, dataset: Any | None = None) -> EnvInfo:
    """Resolve the env spec of a dataset under a protocol and check it can be rebuilt.

    Args:
        dataset_name: catalog short name or Minari id.
        protocol: chooses ``collection`` vs ``eval`` and may override the time limit.
        dataset: an already-open ``MinariDataset`` (default: opened by name).

    Raises:
        DatasetNotFound: not in the catalog; FileNotFoundError: not available locally.
        DatasetError: a reference score or the requirements list has the wrong type.
        EnvMismatchError: the recorded env id/version is not registered here (unless the
            protocol allows a mismatch), or the dataset stores no spec for the choice.
        UnsafeEnvSpecError: the stored spec names another entry point, a kwarg or wrapper
            outside the allow-list (:mod:`eval_harness.spec_allowlist`), or is not a spec.
    """
    from jumpstart_zoo.datasets.minari_io import load_dataset

    entry = catalog.get(dataset_name)
    ds = dataset if dataset is not None else load_dataset(entry.dataset)
    meta = dict(ds.storage.metadata)
    _check_dataset_meta(entry.minari_id, meta)
    key = "env_spec" if protocol.env == "collection" else "eval_env_spec"
    spec_json = meta.get(key) or (meta.get("env_spec") if key == "eval_env_spec" else None)
    if not spec_json:
        raise EnvMismatchError(f"dataset {entry.minari_id} stores no {key}; cannot rebuild its env")
    try:
        stored = json.loads(spec_json)
    except (TypeError, ValueError):
        raise UnsafeEnvSpecError("(document)", spec_json, "the stored spec must be JSON text",
                                 f"{entry.minari_id}'s {key}") from None
    register_env_packages()
    env_id, entry_points = _registered_id(stored, entry, protocol)
    spec_doc = sanitize_spec(stored, env_id, entry.domain, source=f"{entry.minari_id}'s {key}",
                             entry_points=entry_points)
    fills = _fill_from_recipe(spec_doc, stored, entry.domain, env_id)
    if entry.domain == "PointMaze":
        stored_limit = spec_doc.get("max_episode_steps")
        if stored_limit is None or stored_limit > POINTMAZE_CONTINUING_LIMIT:
            spec_doc["max_episode_steps"] = _pointmaze_limit(env_id) or stored_limit
    limit = protocol.time_limit(entry.domain)
    if limit is not None:
        spec_doc["max_episode_steps"] = limit
    used = json.dumps(spec_doc)
    mismatches = requirement_mismatches(meta.get("requirements"), protocol.library_versions,
                                        entry.domain)
    warn_mismatches(mismatches, entry.domain, f"{entry.minari_id} ({entry.domain})")
    return EnvInfo(dataset=entry.dataset, choice=protocol.env, spec_json=used, env_id=env_id,
                   max_episode_steps=spec_doc.get("max_episode_steps"),
                   requirement_mismatches=mismatches, dataset_meta=meta, domain=entry.domain,
                   spec_fills=fills, recorded_max_episode_steps=_recorded_limit(meta))


def _fill_from_recipe(spec_doc: dict[str, Any], stored: dict[str, Any], domain: str,
                      env_id: str) -> list[dict[str, Any]]:
    """Fill ``spec_doc`` from :data:`COLLECTION_ENV_RECIPES` where the stored spec is silent.

    A kwarg is filled only when the stored ``kwargs`` lack it, the time limit only when the
    stored ``max_episode_steps`` is absent or null. Each fill that differs from the registered
    default is logged (one line, once per process).

    Returns:
        ``[{"field", "value", "registered_default"}]`` for every fill made.
    """
    import gymnasium as gym

    recipe = COLLECTION_ENV_RECIPES.get(domain, {})
    stored_kwargs = stored.get("kwargs") if isinstance(stored.get("kwargs"), dict) else {}
    registered = gym.spec(env_id)
    fills: list[dict[str, Any]] = []
    for key, value in recipe.get("kwargs", {}).items():
        if key in stored_kwargs:
            continue
        spec_doc["kwargs"][key] = value
        fills.append({"field": f"kwargs.{key}", "value": value,
                      "registered_default": registered.kwargs.get(key)})
    steps = recipe.get("max_episode_steps")
    if steps and stored.get("max_episode_steps") is None:
        spec_doc["max_episode_steps"] = steps
        fills.append({"field": "max_episode_steps", "value": steps,
                      "registered_default": registered.max_episode_steps})
    for f in fills:
        if f["value"] != f["registered_default"]:
            warn_once(f"fill|{env_id}|{f['field']}|{f['value']}",
                      f"eval_harness: {env_id}: the dataset's spec does not record {f['field']}; "
                      f"filled with {f['value']!r} (the {domain} collection recipe), not the "
                      f"registered default {f['registered_default']!r}")
    return fills


def _version(env_id: str) -> int:
    """The version number of an env id, for sorting (``PointMaze_UMaze-v10`` → 10; none → -1)."""
    from gymnasium.envs.registration import parse_env_id

    version = parse_env_id(env_id)[2]
    return -1 if version is None else version


def _registered_id(stored: dict[str, Any], entry: catalog.DatasetEntry,
                   protocol: Protocol) -> tuple[str, frozenset[str] | None]:
    """The registered env id to build, and the entry points the stored spec may state.

    The stored id when it is registered here; with ``allow_env_mismatch`` the highest
    registered version of the same env (versions compared as numbers: v10 after v2), whose
    stored entry point may then be that of any registered version.

    Raises:
        UnsafeEnvSpecError: the stored id is not a string.
        EnvMismatchError: the id is not registered (and no fallback is allowed or possible).
    """
    import gymnasium as gym
    from gymnasium.envs.registration import parse_env_id

    if not isinstance(stored, dict):
        raise UnsafeEnvSpecError("(document)", stored, "an env spec is a JSON object",
                                 f"{entry.minari_id}'s env spec")
    env_id = stored.get("id")
    if not isinstance(env_id, str) or not env_id or len(env_id) > 200:
        raise UnsafeEnvSpecError("id", env_id, "expected a Gymnasium env id string",
                                 f"{entry.minari_id}'s env spec")
    if env_id in gym.registry:
        return env_id, None
    try:
        ns, name, _ = parse_env_id(env_id)
    except gym.error.Error:
        raise UnsafeEnvSpecError("id", env_id, "not a Gymnasium env id",
                                 f"{entry.minari_id}'s env spec") from None
    others = sorted((k for k in gym.registry if parse_env_id(k)[:2] == (ns, name)), key=_version)
    msg = (f"dataset {entry.minari_id} was recorded on {env_id}, which is not registered here"
           + (f" (available: {', '.join(others)})" if others else ""))
    if not protocol.allow_env_mismatch or not others:
        raise EnvMismatchError(msg + ("; set allow_env_mismatch in the protocol to evaluate on "
                                      "the closest version" if others else ""))
    entries = frozenset(e for k in others if isinstance(e := gym.spec(k).entry_point, str))
    return others[-1], entries


def make_env_fn(info: EnvInfo, render_mode: str | None = None) -> Callable[[], Any]:
    """A zero-argument factory building the env of :attr:`EnvInfo.spec_json`.

    ``render_mode="rgb_array"`` builds it able to render frames (video); rendering reads the
    simulator's state and never changes it.

    The document is checked again and built from the local registry
    (:func:`~eval_harness.spec_allowlist.build_env`), so no string in it can choose code.
    """
    doc = json.loads(info.spec_json)
    domain = catalog.get(info.dataset).domain

    def make() -> Any:
        register_env_packages()
        return build_env(doc, domain, render_mode)

    return make
