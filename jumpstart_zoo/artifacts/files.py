"""The artifact folder: ``model.safetensors`` + ``config.json`` + ``provenance.json`` (+ card).

A *run directory* is what training writes: the first three files. Publishing adds the model
card (``README.md``) and records every file's sha256 in the manifest. Nothing here unpickles:
weights are safetensors, everything else JSON.

``config.json`` (schema 1)::

    {"schema_version": 1, "algorithm": "iql", "backend": "d3rlpy",
     "backend_config": {...},        # what rebuilds the module (d3rlpy LearnableConfigWithShape)
     "hyperparameters": {...},       # the study-level hyperparameters of this run
     "observation_shape": [17],
     "action_space": {"type": "box", "shape": [6], "low": [...], "high": [...]}
                   | {"type": "discrete", "n": 18},
     "preprocessing": {"recipe": "identity", "params": {}},
     "inference": {...}}             # e.g. DT's target_return and action sampler

``provenance.json`` (schema 1) records the dataset (name, Minari id, content sha256), the env
specs (collection and eval, Gymnasium JSON), library versions, code commit, seed, trial number,
search algorithm, gradient steps, epochs, wall time, the training ``device`` (``cpu:0``,
``cuda:0``; optional), ``created_at`` and, once evaluated,
``evaluation`` (protocol, per-episode returns and seeds, normalized score).

The safetensors header metadata carries ``config_sha256``, the sha256 of ``config.json``'s
bytes, so weights cannot be paired with another config unnoticed.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .. import catalog, ids
from ..errors import ArtifactError, DatasetNotFound, IntegrityError
from ..hashing import canonical_json, sha256_bytes

__all__ = [
    "CONFIG_SCHEMA_VERSION",
    "PROVENANCE_SCHEMA_VERSION",
    "MODEL_FILE",
    "CONFIG_FILE",
    "PROVENANCE_FILE",
    "CARD_FILE",
    "RUN_FILES",
    "validate_config",
    "validate_provenance",
    "write_run",
    "read_json",
    "parse_json",
    "read_run",
    "read_tensors",
    "safetensors_metadata",
]

CONFIG_SCHEMA_VERSION = 1
PROVENANCE_SCHEMA_VERSION = 1
MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
PROVENANCE_FILE = "provenance.json"
CARD_FILE = "README.md"
RUN_FILES = (MODEL_FILE, CONFIG_FILE, PROVENANCE_FILE)

#: Largest safetensors JSON header accepted (bytes); the safetensors library's own limit.
MAX_HEADER_BYTES = 100_000_000

_CONFIG_KEYS = {"schema_version", "algorithm", "backend", "backend_config", "hyperparameters",
                "observation_shape", "action_space", "preprocessing", "inference"}
_PROVENANCE_REQUIRED = {"schema_version", "dataset", "env_spec", "libraries", "seed",
                        "created_at"}


def _check_document(doc: Any, where: str, name: str, version: int, required: set[str]) -> None:
    """A JSON object of the expected schema version with every required key."""
    if not isinstance(doc, dict):
        raise ArtifactError(where, f"{name} must hold a JSON object")
    if isinstance(doc.get("schema_version"), bool) or doc.get("schema_version") != version:
        raise ArtifactError(where, f"{name} schema_version {doc.get('schema_version')!r} is not {version}")
    missing = required - set(doc)
    if missing:
        raise ArtifactError(where, f"{name} lacks {sorted(missing)}")


def validate_config(cfg: Any, where: str) -> dict[str, Any]:
    """Check a config.json document; return it.

    Raises:
        ArtifactError: not a dict, wrong schema version, missing/unknown keys, unknown
            algorithm, or a malformed action space.
    """
    _check_document(cfg, where, CONFIG_FILE, CONFIG_SCHEMA_VERSION, _CONFIG_KEYS)
    unknown = set(cfg) - _CONFIG_KEYS
    if unknown:
        raise ArtifactError(where, f"config.json has unknown keys {sorted(unknown)}")
    if not isinstance(cfg["algorithm"], str) or cfg["algorithm"] not in ids.ALGORITHMS:
        raise ArtifactError(where, f"unknown algorithm {_short(cfg['algorithm'])}; valid: "
                                   + ", ".join(ids.ALGORITHMS))
    from ..backends import backend_names

    if not isinstance(cfg["backend"], str) or cfg["backend"] not in backend_names():
        raise ArtifactError(where, f"unknown backend {_short(cfg['backend'])}; valid: "
                                   + ", ".join(backend_names()))
    _check_action_space(cfg["action_space"], where)
    shape = cfg["observation_shape"]
    if not (isinstance(shape, list) and shape and all(isinstance(d, int) and d > 0 for d in shape)):
        raise ArtifactError(where, f"observation_shape must be a list of positive ints, got {shape!r}")
    if not isinstance(cfg["hyperparameters"], dict):
        raise ArtifactError(where, "hyperparameters must be a JSON object")
    prep = cfg["preprocessing"]
    if (not isinstance(prep, dict) or not isinstance(prep.get("recipe"), str)
            or not isinstance(prep.get("params", {}), dict)):
        raise ArtifactError(where, "preprocessing must be {'recipe': <id>, 'params': {...}}")
    if not isinstance(cfg["backend_config"], dict) or not isinstance(cfg["inference"], dict):
        raise ArtifactError(where, "backend_config and inference must be JSON objects")
    return cfg


def _check_action_space(space: Any, where: str) -> None:
    """``{"type": "box", "shape": [d], "low": [...], "high": [...]}`` or ``{"type": "discrete", "n": k}``."""
    if not isinstance(space, dict) or space.get("type") not in ("box", "discrete"):
        raise ArtifactError(where, "action_space must be {'type': 'box'|'discrete', ...}")
    if space["type"] == "discrete":
        n = space.get("n")
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 1 << 20:
            raise ArtifactError(where, f"a discrete action_space needs an integer n in [1, 2^20], "
                                       f"got {_short(n)}")
        return
    if not {"shape", "low", "high"} <= set(space):
        raise ArtifactError(where, "a box action_space needs shape, low and high")
    shape = space["shape"]
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int)
            and not isinstance(shape[0], bool) and 1 <= shape[0] <= 1 << 16):
        raise ArtifactError(where, f"a box action_space shape is [d] with 1 <= d <= 65536, got "
                                   f"{_short(shape)}")
    for bound in ("low", "high"):
        values = space[bound]
        if not (isinstance(values, list) and len(values) == shape[0]
                and all(_is_number(v) or (isinstance(v, float) and math.isinf(v)) for v in values)):
            raise ArtifactError(where, f"a box action_space {bound} must be {shape[0]} numbers, got "
                                       f"{_short(values)}")


def validate_provenance(prov: Any, where: str) -> dict[str, Any]:
    """Check a provenance.json document; return it.

    Raises:
        ArtifactError: not a dict, wrong schema version, missing keys, or a dataset that is not
            in the catalog.
    """
    _check_document(prov, where, PROVENANCE_FILE, PROVENANCE_SCHEMA_VERSION, _PROVENANCE_REQUIRED)
    ds = prov["dataset"]
    if not isinstance(ds, dict) or not isinstance(ds.get("name"), str):
        raise ArtifactError(where, "provenance dataset must be {'name': <short name>, ...}")
    try:
        catalog.get(ds["name"])
    except DatasetNotFound as exc:
        raise ArtifactError(where, str(exc)) from None
    for key in ("trial", "seed"):
        v = prov.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= _INT64):
            raise ArtifactError(where, f"provenance {key} must be a non-negative 64-bit integer, "
                                       f"got {_short(v)}")
    created = prov["created_at"]
    try:
        if not isinstance(created, str):
            raise ValueError
        when = _dt.datetime.fromisoformat(created)
        if not 1970 <= when.year <= 9000:
            raise ValueError
    except ValueError:
        raise ArtifactError(where, f"provenance created_at must be an ISO 8601 timestamp string, "
                                   f"got {_short(created)}") from None
    libs = prov["libraries"]
    if not isinstance(libs, dict) or not all(isinstance(k, str) and (v is None or isinstance(v, str))
                                             for k, v in libs.items()):
        raise ArtifactError(where, "provenance libraries must be {package: version string}, got "
                                   + _short(libs))
    ev = prov.get("evaluation")
    if ev is not None:
        _check_evaluation(ev, where)
    for key in ("search", "study", "code_commit"):
        if prov.get(key) is not None and not isinstance(prov[key], str):
            raise ArtifactError(where, f"provenance {key} must be a string, got {_short(prov[key])}")
    for key in ("gradient_steps", "epochs"):
        v = prov.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= _INT64):
            raise ArtifactError(where, f"provenance {key} must be a non-negative 64-bit integer, "
                                       f"got {_short(v)}")
    dev = prov.get("device")
    if dev is not None and (not isinstance(dev, str) or not _DEVICE.fullmatch(dev)):
        raise ArtifactError(where, f"provenance device must be a device string such as 'cpu:0' or "
                                   f"'cuda:0', got {_short(dev)}")
    if prov.get("wall_time_s") is not None and not _is_number(prov["wall_time_s"]):
        raise ArtifactError(where, f"provenance wall_time_s must be a finite number, got "
                                   f"{_short(prov['wall_time_s'])}")
    return prov


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_evaluation(ev: Any, where: str) -> None:
    """The ``evaluation`` block: an object whose scores are finite numbers and lists are lists."""
    if not isinstance(ev, dict):
        raise ArtifactError(where, f"provenance evaluation must be a JSON object, got {_short(ev)}")
    for key in ("normalized_score", "return_mean", "return_std", "r_random", "r_expert"):
        if ev.get(key) is not None and not _is_number(ev[key]):
            raise ArtifactError(where, f"provenance evaluation.{key} must be a finite number, got "
                                       + _short(ev[key]))
    for key, check in (("returns", _is_number), ("lengths", lambda v: isinstance(v, int)),
                       ("seeds", lambda v: isinstance(v, int))):
        v = ev.get(key)
        if v is not None and (not isinstance(v, list) or not all(check(x) and not isinstance(x, bool)
                                                                 for x in v)):
            raise ArtifactError(where, f"provenance evaluation.{key} must be a list of numbers, "
                                       f"got {_short(v)}")
    for key in ("protocol_id", "env_id", "source"):
        if ev.get(key) is not None and not isinstance(ev[key], str):
            raise ArtifactError(where, f"provenance evaluation.{key} must be a string, got "
                                       + _short(ev[key]))
    if ev.get("n_episodes") is not None and (isinstance(ev["n_episodes"], bool)
                                             or not isinstance(ev["n_episodes"], int)):
        raise ArtifactError(where, f"provenance evaluation.n_episodes must be an integer, got "
                                   f"{_short(ev['n_episodes'])}")


#: Largest config.json / provenance.json read (bytes).
MAX_JSON_BYTES = 16 * 2**20
#: Deepest JSON nesting accepted in an artifact file (d3rlpy configs need about 8).
MAX_JSON_DEPTH = 32
_INT64 = 2**63 - 1
#: A recorded training device: ``cpu``/``cuda``/``mps``/``xpu``, optionally ``:<index>``.
_DEVICE = re.compile(r"(cpu|cuda|mps|xpu)(:\d{1,4})?")


def parse_json(data: bytes, where: str) -> Any:
    """Parse JSON bytes, raising ArtifactError (naming ``where``) on bad JSON or NaN/Infinity."""
    def no_constants(name: str) -> Any:
        raise ValueError(f"{name} is not JSON")

    try:
        doc = json.loads(data, parse_constant=no_constants)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ArtifactError(where, f"not valid JSON: {str(exc)[:200]}") from None
    if _depth(doc) > MAX_JSON_DEPTH:
        raise ArtifactError(where, f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
    return doc


def _depth(doc: Any) -> int:
    """Nesting depth of a parsed JSON document (iterative: no recursion on crafted input)."""
    deepest, stack = 0, [(doc, 1)]
    while stack:
        node, d = stack.pop()
        deepest = max(deepest, d)
        if d > MAX_JSON_DEPTH:
            return d
        if isinstance(node, dict):
            stack.extend((v, d + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, d + 1) for v in node)
    return deepest


def read_json(path: Path) -> Any:
    """Parse a JSON file (a regular file of at most :data:`MAX_JSON_BYTES`), raising ArtifactError."""
    import stat

    try:
        st = path.lstat()
    except FileNotFoundError:
        raise ArtifactError(str(path), "file is missing") from None
    if not stat.S_ISREG(st.st_mode):
        raise ArtifactError(str(path), "is not a regular file (symlinks are not followed)")
    if st.st_size > MAX_JSON_BYTES:
        raise ArtifactError(str(path), f"is {st.st_size} bytes, more than the {MAX_JSON_BYTES} "
                                       "a JSON artifact file may have")
    return parse_json(path.read_bytes(), str(path))


def write_run(
    out_dir: str | Path,
    tensors: Mapping[str, Any],
    config: Mapping[str, Any],
    provenance: Mapping[str, Any],
) -> Path:
    """Write a run directory atomically: all three files appear together or not at all.

    Args:
        out_dir: target folder; must not exist yet (or be empty).
        tensors: flat ``{"<module>.<param>": torch.Tensor}``.
        config: the config.json document (validated here).
        provenance: the provenance.json document (validated here).

    Returns:
        The run directory.

    Raises:
        ArtifactError: invalid config/provenance, or ``out_dir`` exists and is not empty.
    """
    from safetensors.torch import save_file

    out = Path(out_dir)
    validate_config(dict(config), str(out / CONFIG_FILE))
    validate_provenance(dict(provenance), str(out / PROVENANCE_FILE))
    if out.exists() and any(out.iterdir()):
        raise ArtifactError(str(out), "run directory exists and is not empty")
    config_bytes = canonical_json(dict(config))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".incomplete", dir=out.parent))
    try:
        flat = {k: v.detach().cpu().contiguous().clone() for k, v in tensors.items()}
        save_file(flat, str(tmp / MODEL_FILE),
                  metadata={"format": "jumpstart-zoo", "config_sha256": sha256_bytes(config_bytes),
                            "backend": str(config["backend"])})
        (tmp / CONFIG_FILE).write_bytes(config_bytes)
        (tmp / PROVENANCE_FILE).write_bytes(canonical_json(dict(provenance)))
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def read_run(folder: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read and validate ``config.json`` and ``provenance.json`` of a run/artifact folder.

    Raises:
        ArtifactError: a file is missing or malformed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ArtifactError(str(folder), "not a directory")
    for name in RUN_FILES:
        if not (folder / name).is_file():
            raise ArtifactError(str(folder), f"missing {name} (a run directory holds "
                                             + ", ".join(RUN_FILES) + ")")
    config = validate_config(read_json(folder / CONFIG_FILE), str(folder / CONFIG_FILE))
    provenance = validate_provenance(read_json(folder / PROVENANCE_FILE),
                                     str(folder / PROVENANCE_FILE))
    return config, provenance


def safetensors_metadata(data: bytes, where: str) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file held in memory.

    Raises:
        ArtifactError: the bytes are not a safetensors file.
    """
    if len(data) < 8:
        raise ArtifactError(where, "not a safetensors file (too short)")
    n = int.from_bytes(data[:8], "little")
    if n <= 0 or 8 + n > len(data):
        raise ArtifactError(where, "not a safetensors file (bad header length)")
    if n > MAX_HEADER_BYTES:
        raise ArtifactError(where, f"safetensors header of {n} bytes is larger than the "
                                   f"{MAX_HEADER_BYTES} allowed")
    try:
        header = json.loads(data[8:8 + n])
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        raise ArtifactError(where, "not a safetensors file (header is not JSON)") from None
    if not isinstance(header, dict):
        raise ArtifactError(where, "not a safetensors file (the header is not a JSON object)")
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise ArtifactError(where, "safetensors __metadata__ must map names to strings")
    return {str(k): v for k, v in meta.items()}


def read_tensors(model_bytes: bytes, config_bytes: bytes, where: str) -> dict[str, Any]:
    """Load safetensors weights from verified bytes and check they belong to this config.

    The bytes are the ones whose sha256 was checked, so nothing can swap the file between
    verification and use.

    Raises:
        IntegrityError: the header's ``config_sha256`` is not the sha256 of ``config_bytes``.
        ArtifactError: the bytes are not a safetensors file.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load

    meta = safetensors_metadata(model_bytes, where)
    expected = meta.get("config_sha256", "")
    actual = sha256_bytes(config_bytes)
    if expected != actual:
        raise IntegrityError(where, expected, actual,
                             detail=f"its header records config sha256 {expected or '(none)'} "
                                    f"but config.json hashes to {actual}")
    try:
        return load(model_bytes)
    except (SafetensorError, ValueError) as exc:
        raise ArtifactError(where, f"not a readable safetensors file: {exc}") from None
