"""Loading d3rlpy ``.d3`` files without executing code from them.

A ``.d3`` file (``LearnableBase.save``) is a pickle of
``{"torch": <bytes of torch.save(state dicts)>, "config": <JSON str>, "version": <str>}``.
The outer pickle is read with an unpickler that resolves **no globals at all** beyond plain
builtin containers, so a crafted file cannot reach ``os.system`` or any other callable. The
inner checkpoint is read with ``torch.load(weights_only=True)``, torch's restricted unpickler
that admits only tensors and primitive containers. The config is JSON, rebuilt by d3rlpy's
own ``LearnableConfigWithShape.deserialize``.
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path
from typing import Any

from ..errors import ArtifactError, UnsafePickleError

__all__ = ["ALLOWED_GLOBALS", "read_d3", "load_d3_algo"]

#: Globals the outer pickle may reference (the d3rlpy writer needs none of them).
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset({
    ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "str"),
    ("builtins", "bytes"), ("builtins", "int"), ("builtins", "float"), ("builtins", "bool"),
    ("collections", "OrderedDict"),
})


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, f: Any, path: str):
        super().__init__(f)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(self._path, f"{module}.{name}",
                                sorted(f"{m}.{n}" for m, n in ALLOWED_GLOBALS))

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(self._path, f"persistent id {pid!r}", [])


def read_d3(path: str | Path) -> tuple[dict[str, Any], dict[str, Any], str]:
    """Read a ``.d3`` file safely.

    Returns:
        ``(checkpoint, config, version)``: the state dicts by module name, the
        ``LearnableConfigWithShape`` JSON document, and the d3rlpy version that wrote it.

    Raises:
        UnsafePickleError: the file references any global outside :data:`ALLOWED_GLOBALS`, or
            its torch payload needs more than tensors and primitives.
        ArtifactError: the file is not a d3rlpy ``.d3`` file.
    """
    import torch

    p = str(path)
    try:
        with open(p, "rb") as f:
            obj = _RestrictedUnpickler(f, p).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError) as exc:
        raise ArtifactError(p, f"not a d3rlpy .d3 file: {exc}") from None
    if not isinstance(obj, dict) or not {"torch", "config"} <= set(obj):
        raise ArtifactError(p, "not a d3rlpy .d3 file (expected a dict with 'torch' and 'config')")
    if not isinstance(obj["torch"], bytes) or not isinstance(obj["config"], str):
        raise ArtifactError(p, "malformed .d3 file: 'torch' must be bytes and 'config' JSON text")
    try:
        checkpoint = torch.load(io.BytesIO(obj["torch"]), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise UnsafePickleError(p, f"torch payload ({str(exc).splitlines()[0][:200]})",
                                ["torch tensors", "primitive containers"]) from None
    except Exception as exc:  # corrupt zip etc.
        raise ArtifactError(p, f"unreadable torch payload: {exc}") from None
    try:
        config = json.loads(obj["config"])
    except json.JSONDecodeError as exc:
        raise ArtifactError(p, f"config is not JSON: {exc}") from None
    return checkpoint, config, str(obj.get("version", "unknown"))


def load_d3_algo(path: str | Path) -> tuple[Any, str]:
    """Rebuild the d3rlpy algorithm stored in a ``.d3`` file, safely.

    Returns:
        ``(algo, d3rlpy_version_that_wrote_it)``.

    Raises:
        UnsafePickleError, ArtifactError: as :func:`read_d3`, or state dicts that do not fit.
    """
    import torch
    from d3rlpy.base import LearnableConfigWithShape

    checkpoint, config, version = read_d3(path)
    try:
        algo = LearnableConfigWithShape.deserialize(json.dumps(config)).create(device="cpu:0")
    except Exception as exc:
        raise ArtifactError(str(path), f"d3rlpy cannot rebuild its config: {exc}") from None
    assert algo.impl is not None
    for key, obj in algo.impl.modules.create_checkpointer("cpu:0").modules.items():
        if key not in checkpoint:
            raise ArtifactError(str(path), f"checkpoint lacks '{key}'")
        if isinstance(obj, torch.nn.Module):
            try:
                obj.load_state_dict(checkpoint[key], strict=True)
            except (RuntimeError, TypeError) as exc:
                raise ArtifactError(str(path), f"weights do not fit '{key}': {exc}") from None
    algo.impl.modules.set_eval()
    return algo, version
