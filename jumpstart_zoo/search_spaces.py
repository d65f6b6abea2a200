"""The study's hyperparameter search spaces, read from ``manifests/search_spaces.json``.

Each parameter is a dict ``{"name", "dist", "label", "low"/"high" | "choices"}`` with ``dist``
one of ``loguniform``, ``uniform``, ``int``, ``categorical``. The file is data of record; this
module only reads it (regenerate with ``scripts/build_search_spaces.py``).
"""

from __future__ import annotations

import functools
import json
from typing import Any, Literal

from ._resources import manifests_dir
from .errors import UnknownAlgorithm

__all__ = ["ActionSpaceKind", "load", "params", "algorithms", "typed_params"]

ActionSpaceKind = Literal["continuous", "discrete"]


@functools.lru_cache(maxsize=1)
def load() -> dict[str, Any]:
    """The whole search-space document (budgets, notes, spaces)."""
    return json.loads((manifests_dir() / "search_spaces.json").read_text())


def algorithms(action_space: ActionSpaceKind) -> list[str]:
    """Algorithms the study tuned for this kind of action space."""
    return list(load()["spaces"][action_space])


def params(algorithm: str, action_space: ActionSpaceKind) -> list[dict[str, Any]]:
    """The search space of one algorithm.

    Raises:
        UnknownAlgorithm: the study did not run this algorithm on this kind of action space.
    """
    spaces = load()["spaces"][action_space]
    if algorithm not in spaces:
        raise UnknownAlgorithm(algorithm, list(spaces),
                               reason=f"the study has no {action_space}-action search space for")
    return list(spaces[algorithm])


def _value_type(p: dict[str, Any]) -> str:
    if p["dist"] in ("loguniform", "uniform"):
        return "float"
    if p["dist"] == "int":
        return "int"
    choices = p["choices"]
    if all(isinstance(v, bool) for v in choices) or all(isinstance(v, str) for v in choices):
        return "string"
    if all(isinstance(v, int) for v in choices):
        return "int"
    return "float"


@functools.lru_cache(maxsize=1)
def typed_params() -> dict[str, dict[str, str]]:
    """``{algorithm: {param: "float"|"int"|"string"}}`` over both action-space kinds.

    These become the manifest's typed hyperparameter columns ``hp.<algorithm>.<param>``.
    """
    out: dict[str, dict[str, str]] = {}
    for space in load()["spaces"].values():
        for algo, plist in space.items():
            for p in plist:
                out.setdefault(algo, {})[p["name"]] = _value_type(p)
    return out
