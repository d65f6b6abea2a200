"""Backends: build, export and wrap trained modules. Imported lazily (d3rlpy is heavy).

One small interface (:class:`~jumpstart_zoo.backends.base.Backend`) and two registries, both
plain dicts: :data:`ALGORITHM_BACKENDS` maps a study algorithm to the backend that serves it,
and :data:`_LOADERS` maps a backend name to a function that imports and returns it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

from ..errors import UnknownAlgorithm
from ..ids import ALGORITHMS

if TYPE_CHECKING:
    from .base import Backend

__all__ = ["ALGORITHM_BACKENDS", "register_backend", "get_backend", "backend_for", "backend_names"]

#: Which backend serves which study algorithm. ACT, VQ-BeT and Diffusion Policy join when their
#: native implementations land.
ALGORITHM_BACKENDS: dict[str, str] = {
    "bc": "d3rlpy", "bcp": "d3rlpy", "bcq": "d3rlpy", "cql": "d3rlpy", "dt": "d3rlpy",
    "iql": "d3rlpy", "rebrac": "d3rlpy", "act": "chunked", "diffusion": "chunked",
    "vqbet": "chunked",
}

_LOADERS: dict[str, Callable[[], Backend]] = {}


def register_backend(name: str) -> Callable[[Callable[[], Backend]], Callable[[], Backend]]:
    """Decorator: register a zero-argument loader that imports and returns a backend.

    Raises:
        ValueError: a backend of that name is already registered.
    """

    def deco(loader: Callable[[], Backend]) -> Callable[[], Backend]:
        if name in _LOADERS:
            raise ValueError(f"backend '{name}' is already registered")
        _LOADERS[name] = loader
        return loader

    return deco


@register_backend("d3rlpy")
def _load_d3rlpy() -> Backend:
    from .d3rlpy_backend import D3rlpyBackend

    return D3rlpyBackend()


@register_backend("chunked")
def _load_chunked() -> Backend:
    from ..chunked.backend import ChunkedBackend

    return ChunkedBackend()


def backend_names() -> list[str]:
    """Registered backend names."""
    return sorted(_LOADERS)


@functools.cache
def get_backend(name: str) -> Backend:
    """The backend called ``name`` (imported on first use).

    Raises:
        UnknownAlgorithm: no backend of that name.
    """
    if name not in _LOADERS:
        raise UnknownAlgorithm(name, backend_names(), reason="unknown backend")
    return _LOADERS[name]()


def backend_for(algorithm: str) -> Backend:
    """The backend serving a study algorithm.

    Raises:
        UnknownAlgorithm: not a study algorithm, or not served by any backend yet.
    """
    if algorithm not in ALGORITHMS:
        raise UnknownAlgorithm(algorithm, ALGORITHMS)
    if algorithm not in ALGORITHM_BACKENDS:
        raise UnknownAlgorithm(algorithm, sorted(ALGORITHM_BACKENDS),
                               reason="no backend implements algorithm")
    return get_backend(ALGORITHM_BACKENDS[algorithm])
