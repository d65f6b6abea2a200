"""What a dataset's stored env spec may change about the locally registered env — nothing else.

A Minari dataset stores the Gymnasium ``EnvSpec`` it was recorded on as JSON. That JSON is data
from a file, and ``gym.make`` on it would import whatever ``entry_point`` (or wrapper entry
point) it names: a crafted ``metadata.json`` could run ``os:system``. So the harness never
builds an env from the stored spec. It starts from ``gymnasium.spec(id)`` — the spec this
machine's installed packages registered — and applies only:

- ``kwargs`` equal to the registered default, or named in :data:`DOMAIN_KWARGS` for the
  dataset's domain with a value its validator accepts (maze maps, ``continuing_task``,
  ``reset_target``, ``reward_type``, Atari's ``repeat_action_probability``/``frameskip``, ...);
- ``max_episode_steps`` (a positive integer up to :data:`MAX_EPISODE_STEPS`);
- ``additional_wrappers`` entries named in :data:`WRAPPERS` with their exact entry point and no
  kwargs outside the wrapper's allowed ones; the wrapper class comes from that table, never from
  the file.

``entry_point`` and ``vector_entry_point`` must equal the registered ones. Anything else raises
:class:`~eval_harness.errors.UnsafeEnvSpecError` naming the field, before any env is made.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

from .errors import UnsafeEnvSpecError

__all__ = ["DOMAIN_KWARGS", "WRAPPERS", "MAX_EPISODE_STEPS", "SPEC_FIELDS", "sanitize_spec",
           "build_env"]

#: Longest time limit a stored spec may set (PointMaze's continuing task stores 1,000,000).
MAX_EPISODE_STEPS = 10_000_000
#: The fields of a Gymnasium ``EnvSpec`` JSON document.
SPEC_FIELDS = frozenset({"id", "entry_point", "reward_threshold", "nondeterministic",
                         "max_episode_steps", "order_enforce", "disable_env_checker", "kwargs",
                         "namespace", "name", "version", "additional_wrappers",
                         "vector_entry_point", "autoreset", "apply_api_compatibility"})

_MAZE_CELLS = {0, 1, "g", "r", "c"}
_KITCHEN_TASKS = {"microwave", "kettle", "light switch", "slide cabinet", "hinge cabinet",
                  "bottom burner", "top burner"}


def _is_bool(v: Any) -> bool:
    return isinstance(v, bool)


def _number_in(lo: float, hi: float) -> Callable[[Any], bool]:
    def check(v: Any) -> bool:
        return (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                and lo <= v <= hi)
    return check


def _int_in(lo: int, hi: int) -> Callable[[Any], bool]:
    def check(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi
    return check


def _one_of(*choices: Any) -> Callable[[Any], bool]:
    def check(v: Any) -> bool:
        return isinstance(v, (str, int)) and not isinstance(v, bool) and v in choices
    return check


def _maze_map(v: Any) -> bool:
    """A list of at most 64 rows of at most 64 cells, each 0, 1, 'g', 'r' or 'c'."""
    if not isinstance(v, list) or not 0 < len(v) <= 64:
        return False
    return all(isinstance(row, list) and 0 < len(row) <= 64
               and all(not isinstance(c, bool) and isinstance(c, (int, str)) and c in _MAZE_CELLS
                       for c in row) for row in v)


def _kitchen_tasks(v: Any) -> bool:
    return (isinstance(v, list) and len(v) <= len(_KITCHEN_TASKS)
            and all(isinstance(t, str) and t in _KITCHEN_TASKS for t in v))


_MAZE = {"maze_map": (_maze_map, "a list of ≤ 64 rows of ≤ 64 cells in 0, 1, 'g', 'r', 'c'"),
         "reward_type": (_one_of("sparse", "dense"), "'sparse' or 'dense'"),
         "continuing_task": (_is_bool, "a bool"),
         "reset_target": (_is_bool, "a bool")}

#: Per catalog domain: kwarg → (validator, description of the valid values). A kwarg equal to
#: the registered default is always accepted.
DOMAIN_KWARGS: dict[str, dict[str, tuple[Callable[[Any], bool], str]]] = {
    "PointMaze": _MAZE,
    "AntMaze": _MAZE,
    "Atari": {
        "repeat_action_probability": (_number_in(0.0, 1.0), "a number in [0, 1]"),
        "frameskip": (_int_in(1, 32), "an integer in [1, 32]"),
        "full_action_space": (_is_bool, "a bool"),
        "max_num_frames_per_episode": (_int_in(1, 10**8), "a positive integer"),
        "obs_type": (_one_of("rgb", "grayscale", "ram"), "'rgb', 'grayscale' or 'ram'"),
        "mode": (lambda v: v is None or _int_in(0, 255)(v), "None or an integer in [0, 255]"),
        "difficulty": (lambda v: v is None or _int_in(0, 255)(v), "None or an integer in [0, 255]"),
    },
    "Kitchen": {
        "tasks_to_complete": (_kitchen_tasks, "a list of " + ", ".join(sorted(_KITCHEN_TASKS))),
        "terminate_on_tasks_completed": (_is_bool, "a bool"),
        "remove_task_when_completed": (_is_bool, "a bool"),
        "object_noise_ratio": (_number_in(0.0, 1.0), "a number in [0, 1]"),
        "robot_noise_ratio": (_number_in(0.0, 1.0), "a number in [0, 1]"),
    },
    "Adroit": {"reward_type": (_one_of("dense", "sparse"), "'dense' or 'sparse'")},
    "MuJoCo": {},
    "Classic": {},
}


def _flatten_observation() -> Any:
    from gymnasium.wrappers import FlattenObservation

    return FlattenObservation


#: Wrappers a stored spec may list: name → (entry point it must state, allowed kwargs, class
#: loader). The class is taken from here, never imported from the file's string.
WRAPPERS: dict[str, tuple[str, frozenset[str], Callable[[], Any]]] = {
    "FlattenObservation": ("gymnasium.wrappers.transform_observation:FlattenObservation",
                           frozenset(), _flatten_observation),
}


def _check_kwargs(stored: Any, local: dict[str, Any], domain: str, source: str) -> dict[str, Any]:
    if stored is None:
        return {}
    if not isinstance(stored, dict):
        raise UnsafeEnvSpecError("kwargs", stored, "kwargs must be a JSON object", source)
    allowed = DOMAIN_KWARGS.get(domain, {})
    out: dict[str, Any] = {}
    for key, value in stored.items():
        if key in local and _same(value, local[key]):
            continue
        if key not in allowed:
            valid = sorted(allowed) or ["(none for this domain)"]
            raise UnsafeEnvSpecError(f"kwargs.{key}", value,
                                     f"the {domain} domain may set only " + ", ".join(valid)
                                     + " (or a registered default unchanged)", source)
        check, description = allowed[key]
        if not check(value):
            raise UnsafeEnvSpecError(f"kwargs.{key}", value, f"expected {description}", source)
        out[key] = value
    return out


def _same(a: Any, b: Any) -> bool:
    """Equal as JSON (tuples and lists alike), without trusting ``a``'s ``__eq__``."""
    try:
        return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    except (TypeError, ValueError):
        return False


def _check_wrappers(stored: Any, source: str) -> list[dict[str, Any]]:
    if stored is None:
        return []
    if not isinstance(stored, list):
        raise UnsafeEnvSpecError("additional_wrappers", stored, "expected a list", source)
    out = []
    for i, wrapper in enumerate(stored):
        where = f"additional_wrappers[{i}]"
        if not isinstance(wrapper, dict):
            raise UnsafeEnvSpecError(where, wrapper, "expected {name, entry_point, kwargs}", source)
        name = wrapper.get("name")
        if name not in WRAPPERS:
            raise UnsafeEnvSpecError(f"{where}.name", name, "allowed wrappers: "
                                     + ", ".join(sorted(WRAPPERS)), source)
        entry, kwargs_ok, _ = WRAPPERS[name]
        if wrapper.get("entry_point") != entry:
            raise UnsafeEnvSpecError(f"{where}.entry_point", wrapper.get("entry_point"),
                                     f"{name} must be {entry}", source)
        kwargs = wrapper.get("kwargs") or {}
        if not isinstance(kwargs, dict) or set(kwargs) - kwargs_ok:
            raise UnsafeEnvSpecError(f"{where}.kwargs", kwargs, f"{name} takes "
                                     + (", ".join(sorted(kwargs_ok)) or "no kwargs"), source)
        unknown = set(wrapper) - {"name", "entry_point", "kwargs"}
        if unknown:
            raise UnsafeEnvSpecError(f"{where}.{sorted(unknown)[0]}", wrapper[sorted(unknown)[0]],
                                     "a wrapper entry has only name, entry_point, kwargs", source)
        out.append({"name": name, "entry_point": entry, "kwargs": dict(kwargs)})
    return out


def sanitize_spec(stored: Any, env_id: str, domain: str, *, source: str = "the dataset's env spec",
                  entry_points: frozenset[str] | None = None) -> dict[str, Any]:
    """The env spec to build: the registered spec of ``env_id`` with the stored spec's allowed fields.

    Args:
        stored: the spec document read from the dataset (a JSON object).
        env_id: the registered id to build (the stored id, or its closest registered version).
        domain: the catalog domain, which selects :data:`DOMAIN_KWARGS`.
        source: names the document in error messages.
        entry_points: entry points the stored spec may state (default: the registered one of
            ``env_id``; a version fallback passes those of every version of the env).

    Returns:
        A Gymnasium ``EnvSpec`` JSON document (``id``, ``entry_point``, ``kwargs``,
        ``max_episode_steps``, ``additional_wrappers``, ...) built from the local registry.

    Raises:
        UnsafeEnvSpecError: an unknown field, a differing entry point, a kwarg outside the
            allow-list or with a bad value, a bad time limit, or a wrapper not allowed.
    """
    import gymnasium as gym

    if not isinstance(stored, dict):
        raise UnsafeEnvSpecError("(document)", stored, "an env spec is a JSON object", source)
    unknown = sorted(set(stored) - SPEC_FIELDS)
    if unknown:
        raise UnsafeEnvSpecError(unknown[0], stored[unknown[0]], "an EnvSpec has only "
                                 + ", ".join(sorted(SPEC_FIELDS)), source)
    if not isinstance(env_id, str) or env_id not in gym.registry:
        raise UnsafeEnvSpecError("id", env_id, "not an env registered here", source)
    local = gym.spec(env_id)
    local_entry = local.entry_point if isinstance(local.entry_point, str) else None
    allowed_entries = entry_points or frozenset({local_entry} - {None})
    if "entry_point" in stored and stored["entry_point"] not in allowed_entries:
        raise UnsafeEnvSpecError("entry_point", stored["entry_point"],
                                 f"{env_id} is registered here as {local_entry}", source)
    if stored.get("vector_entry_point") not in (None, local.vector_entry_point):
        raise UnsafeEnvSpecError("vector_entry_point", stored["vector_entry_point"],
                                 f"{env_id} is registered with {local.vector_entry_point!r}", source)
    steps = stored.get("max_episode_steps", local.max_episode_steps)
    if steps is not None and not _int_in(1, MAX_EPISODE_STEPS)(steps):
        raise UnsafeEnvSpecError("max_episode_steps", steps,
                                 f"expected null or an integer in [1, {MAX_EPISODE_STEPS}]", source)
    for flag in ("order_enforce", "disable_env_checker", "nondeterministic"):
        if flag in stored and not isinstance(stored[flag], bool):
            raise UnsafeEnvSpecError(flag, stored[flag], "expected a bool", source)
    kwargs = {**local.kwargs, **_check_kwargs(stored.get("kwargs"), dict(local.kwargs), domain,
                                              source)}
    return {"id": env_id, "entry_point": local_entry, "reward_threshold": local.reward_threshold,
            "nondeterministic": local.nondeterministic, "max_episode_steps": steps,
            "order_enforce": local.order_enforce, "disable_env_checker": local.disable_env_checker,
            "kwargs": kwargs,
            "additional_wrappers": _check_wrappers(stored.get("additional_wrappers"), source),
            "vector_entry_point": local.vector_entry_point}


def build_env(doc: dict[str, Any], domain: str, render_mode: str | None = None) -> Any:
    """Make the env of a sanitized spec document (re-checked here), wrappers from :data:`WRAPPERS`.

    ``render_mode`` (``"rgb_array"`` for video, else None) is passed to ``gym.make``; it is the
    harness's choice, never the dataset's (the stored spec's own ``render_mode`` is not used).

    Raises:
        UnsafeEnvSpecError: the document does not pass :func:`sanitize_spec`.
    """
    import gymnasium as gym

    from jumpstart_zoo.env_packages import drop_maze_model_file

    clean = sanitize_spec(doc, doc.get("id", ""), domain, source="the env spec to build")
    kwargs = dict(clean["kwargs"])
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    env = gym.make(clean["id"], max_episode_steps=clean["max_episode_steps"], **kwargs)
    drop_maze_model_file(env)  # gymnasium-robotics leaves it in the temp folder
    for wrapper in clean["additional_wrappers"]:
        env = WRAPPERS[wrapper["name"]][2]()(env, **wrapper["kwargs"])
    return env
