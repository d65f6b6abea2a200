"""Loading d3rlpy ``.d3`` files without executing code from them.

A ``.d3`` file (d3rlpy 2.8's ``LearnableBase.save`` → ``dump_learnable``) is
``pickle.dump({"torch": <bytes of torch.save(state dicts)>, "config": <JSON str>,
"version": <str>})``: a dict of a bytes and two strings, which pickle builds from opcodes
alone (``EMPTY_DICT``, ``BINBYTES``, ``BINUNICODE``, ...). So :func:`read_d3`:

1. refuses a file over :data:`MAX_D3_BYTES` (``os.stat``, before opening it) or that is not a
   regular file;
2. scans the outer pickle's opcodes (:func:`~.pickle_scan.scan_pickle`) and refuses every
   opcode that can fetch or call code: **no global is allowed at all**
   (:data:`ALLOWED_GLOBALS` is empty), so neither ``os.system`` nor ``bytes(10**9)`` is
   reachable, and ``BUILD``/``REDUCE`` never run;
3. unpickles it with an unpickler that resolves nothing (a second line of defence);
4. checks the torch payload's zip and state-dict pickle (:mod:`.torch_payload`: sizes,
   compression ratios, storage sizes, a narrow global list) before
   ``torch.load(weights_only=True)``.

The config is JSON, rebuilt by d3rlpy's own ``LearnableConfigWithShape.deserialize``. Every
failure is an :class:`~jumpstart_zoo.errors.ArtifactError`, or an
:class:`~jumpstart_zoo.errors.UnsafePickleError` for a pickle that references code.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import stat
from pathlib import Path
from typing import Any

from ..errors import ArtifactError, JumpStartZooError, UnsafePickleError
from .pickle_scan import scan_pickle
from .torch_payload import load_checkpoint

__all__ = ["ALLOWED_GLOBALS", "MAX_D3_BYTES", "MAX_D3_OPCODES", "read_d3", "load_d3_algo"]

#: Globals the outer pickle may reference: none (the d3rlpy writer needs none of them).
ALLOWED_GLOBALS: frozenset[str] = frozenset()
#: Largest ``.d3`` file read (checked with ``os.stat`` before the file is opened).
MAX_D3_BYTES = 512 << 20
#: Most opcodes the outer pickle may have (d3rlpy writes about 20).
MAX_D3_OPCODES = 10_000
_KEYS = {"torch", "config", "version"}


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves no global and no persistent id (the opcode scan already refused them)."""

    def __init__(self, f: Any, path: str):
        super().__init__(f)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        raise UnsafePickleError(self._path, f"{module}.{name}", sorted(ALLOWED_GLOBALS))

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(self._path, "a persistent id", [])


def _read_bounded(p: str) -> bytes:
    """The file's bytes, refusing it unopened when it is over :data:`MAX_D3_BYTES`."""
    try:
        st = os.stat(p)
    except OSError as exc:
        raise ArtifactError(p, f"cannot stat the .d3 file: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ArtifactError(p, "not a regular file")
    if st.st_size > MAX_D3_BYTES:
        raise ArtifactError(p, f"the .d3 file is {st.st_size} bytes, more than the "
                               f"{MAX_D3_BYTES}-byte cap; refused unread")
    try:
        with open(p, "rb") as f:
            data = f.read(st.st_size + 1)  # read(n) allocates n bytes up front: not the cap
    except OSError as exc:
        raise ArtifactError(p, f"cannot read the .d3 file: {exc.strerror}") from None
    if len(data) != st.st_size:
        raise ArtifactError(p, "the .d3 file changed size while it was read")
    return data


def read_d3(path: str | Path) -> tuple[dict[str, Any], dict[str, Any], str]:
    """Read a ``.d3`` file safely (the steps of the module docstring).

    Returns:
        ``(checkpoint, config, version)``: the state dicts by module name, the
        ``LearnableConfigWithShape`` JSON document, and the d3rlpy version that wrote it.

    Raises:
        UnsafePickleError: the outer pickle has any opcode that fetches or calls code, or its
            torch payload names a global outside the state-dict list.
        ArtifactError: over the size cap, not a d3rlpy ``.d3`` file, or a torch payload that
            fails a size, ratio or consistency check or that torch cannot read.
    """
    p = str(path)
    data = _read_bounded(p)
    scan_pickle(data, p, what="the .d3 file", allowed_globals=ALLOWED_GLOBALS,
                max_opcodes=MAX_D3_OPCODES)
    try:
        obj = _RestrictedUnpickler(io.BytesIO(data), p).load()
    except JumpStartZooError:
        raise
    except Exception as exc:  # anything the scan let through that pickle still rejects
        raise ArtifactError(p, f"not a d3rlpy .d3 file: {type(exc).__name__}: "
                               f"{str(exc)[:300]}") from None
    del data
    if not isinstance(obj, dict) or not {"torch", "config"} <= set(obj) or not set(obj) <= _KEYS:
        raise ArtifactError(p, "not a d3rlpy .d3 file (expected a dict with keys 'torch', "
                               "'config' and 'version')")
    if not isinstance(obj["torch"], bytes) or not isinstance(obj["config"], str):
        raise ArtifactError(p, "malformed .d3 file: 'torch' must be bytes and 'config' JSON text")
    if not isinstance(obj.get("version", ""), str):
        raise ArtifactError(p, "malformed .d3 file: 'version' must be text")
    checkpoint = load_checkpoint(obj["torch"], p)
    try:
        config = json.loads(obj["config"])
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ArtifactError(p, f"config is not JSON: {type(exc).__name__}") from None
    if not isinstance(config, dict):
        raise ArtifactError(p, "config is not a JSON object")
    return checkpoint, config, str(obj.get("version", "unknown"))


def _build(config: dict[str, Any], device: str) -> tuple[Any, dict[str, Any]]:
    """The algorithm a config describes, and its checkpointed objects by name."""
    import contextlib

    import torch
    from d3rlpy.base import LearnableConfigWithShape

    from ..train.schedules import register_d3rlpy_factories

    # a .d3 written by a run trained here names our LR schedule factories (by type name only:
    # the classes are ours, registered here, never taken from the file)
    register_d3rlpy_factories()
    # d3rlpy builds modules on the default device, then moves them: for "meta", build there
    where = torch.device("meta") if device == "meta" else contextlib.nullcontext()
    with where:
        algo = LearnableConfigWithShape.deserialize(json.dumps(config)).create(device=device)
    if algo.impl is None:
        raise ValueError("the config builds no implementation")
    return algo, algo.impl.modules.create_checkpointer(device).modules


def _shapes(state: Any) -> dict[str, tuple[int, ...]] | None:
    import torch

    if not isinstance(state, dict):
        return None
    return {str(k): tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)}


def load_d3_algo(path: str | Path) -> tuple[Any, str]:
    """Rebuild the d3rlpy algorithm stored in a ``.d3`` file, safely.

    The config is first built on torch's ``meta`` device (no memory behind the tensors) and
    every module's parameter names and shapes are compared with the checkpoint's, so a config
    that asks for networks larger than the (size-capped) checkpoint allocates nothing; only a
    config that matches is then built on the CPU and loaded.

    Returns:
        ``(algo, d3rlpy_version_that_wrote_it)``.

    Raises:
        UnsafePickleError, ArtifactError: as :func:`read_d3`, or state dicts that do not fit.
    """
    import torch

    p = str(path)
    checkpoint, config, version = read_d3(path)
    try:
        _, planned = _build(config, "meta")
    except Exception as exc:
        raise ArtifactError(p, f"d3rlpy cannot rebuild its config: {type(exc).__name__}: "
                               f"{str(exc)[:300]}") from None
    for key, obj in planned.items():
        if key not in checkpoint:
            raise ArtifactError(p, f"checkpoint lacks '{key}'")
        if isinstance(obj, torch.nn.Module):
            want, have = _shapes(obj.state_dict()), _shapes(checkpoint[key])
            if want != have:
                diff = sorted(set((want or {}).items()) ^ set((have or {}).items()))[:3]
                raise ArtifactError(p, f"weights do not fit '{key}': the config and the "
                                       f"checkpoint disagree on {diff}")
    try:
        algo, modules = _build(config, "cpu:0")
        for key, obj in modules.items():
            if isinstance(obj, torch.nn.Module):
                obj.load_state_dict(checkpoint[key], strict=True)
        algo.impl.modules.set_eval()
    except Exception as exc:
        raise ArtifactError(p, f"weights do not load: {type(exc).__name__}: "
                               f"{str(exc)[:300]}") from None
    return algo, version
