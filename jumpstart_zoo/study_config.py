"""The study's fixed (non-searched) settings, one data file per algorithm.

``manifests/study/<algorithm>.json`` holds what the study's trainers set without searching
(``manifests/reference/study_settings.md`` §1–2, with the source file of each): batch size,
the optimizer (AdamW, betas, eps, default weight decay and clip), the LR schedule and its
warmup, the encoder, extra d3rlpy config fields per action kind, reward scaling, observation
scaling, and for the chunked algorithms the model-size presets (``models``: ``study``,
``lerobot``, ``small``). Training reads these files; nothing here is a constant in code.

Document shape (``schema_version`` 1)::

    {"schema_version": 1, "algorithm": "iql", "source": "...", "batch_size": 256,
     "optimizer": {"name": "adamw", "betas": [0.9, 0.999], "eps": 1e-8,
                   "weight_decay": 0.0, "grad_clip": 1.0},
     "schedule": {"kind": "constant" | "warmup-cosine", "warmup_steps": 1000,
                  "atari_warmup_steps": 100?},
     "encoder": {...}?, "d3rlpy": {"continuous": {...}, "discrete": {...}}?,
     "reward_scaling": "inverse-return-std" | null?, "observation_scaler": "standard" | null?,
     "atari_epochs": "int(15000*256/transitions)"?, "models": {"study": {...}, ...}?,
     "notes": "..."?}
"""

from __future__ import annotations

import functools
import json
from typing import Any

from ._resources import manifests_dir
from .errors import ManifestError, UnknownAlgorithm

__all__ = ["MODEL_PRESETS", "algorithms", "load", "schedule", "model_preset", "atari_epochs"]

#: Model-size presets of the chunked algorithms: the study's sizes (default), LeRobot's, the
#: CPU demo's.
MODEL_PRESETS: tuple[str, ...] = ("study", "lerobot", "small")

_KEYS = {"schema_version", "algorithm", "source", "batch_size", "optimizer", "schedule", "encoder",
         "d3rlpy", "reward_scaling", "observation_scaler", "atari_epochs", "models", "notes",
         "normalization", "inference", "stages"}
_MAX_BYTES = 1 << 20


def _folder() -> Any:
    return manifests_dir() / "study"


def algorithms() -> list[str]:
    """Algorithms with a study configuration file."""
    return sorted(p.stem for p in _folder().glob("*.json"))


@functools.cache
def load(algorithm: str) -> dict[str, Any]:
    """The study configuration of ``algorithm``, validated (cached: do not mutate it).

    Raises:
        UnknownAlgorithm: no file for ``algorithm``.
        ManifestError: the file is malformed (over 1 MiB, not JSON, unknown key, wrong
            algorithm, bad schedule or batch size).
    """
    valid = algorithms()
    if algorithm not in valid:
        raise UnknownAlgorithm(algorithm, valid, reason="no study configuration for")
    path = _folder() / f"{algorithm}.json"
    raw = path.read_bytes()
    if len(raw) > _MAX_BYTES:
        raise ManifestError(f"{path}: {len(raw)} bytes, over the {_MAX_BYTES}-byte cap")
    try:
        doc = json.loads(raw)
    except ValueError as exc:
        raise ManifestError(f"{path}: not JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("schema_version") != 1 or doc.get("algorithm") != algorithm:
        raise ManifestError(f"{path}: not a schema_version 1 study configuration of {algorithm!r}")
    unknown = sorted(set(doc) - _KEYS)
    if unknown:
        raise ManifestError(f"{path}: unknown key(s) {unknown}; valid: {sorted(_KEYS)}")
    from .train.schedules import SCHEDULE_KINDS

    kind = doc.get("schedule", {}).get("kind", "constant")
    if kind not in SCHEDULE_KINDS:
        raise ManifestError(f"{path}: schedule kind {kind!r}; valid: {list(SCHEDULE_KINDS)}")
    if not isinstance(doc.get("batch_size"), int) or doc["batch_size"] < 1:
        raise ManifestError(f"{path}: batch_size must be a positive integer")
    return doc


def schedule(algorithm: str, *, atari: bool = False) -> tuple[str, int]:
    """``(kind, warmup steps)`` of the study's LR schedule for ``algorithm``.

    Atari uses ``atari_warmup_steps`` where the file gives one (DT: 100).
    """
    s = load(algorithm).get("schedule", {"kind": "constant"})
    warm = s.get("atari_warmup_steps", s.get("warmup_steps", 0)) if atari else s.get("warmup_steps", 0)
    return str(s.get("kind", "constant")), int(warm)


def model_preset(algorithm: str, preset: str | None) -> dict[str, Any]:
    """The sizes of a chunked algorithm's model preset (``None`` = ``study``).

    Raises:
        InvalidOption: an unknown preset.
        UnknownAlgorithm: ``algorithm`` has no model presets.
    """
    from .errors import InvalidOption

    models = load(algorithm).get("models")
    if not models:
        raise UnknownAlgorithm(algorithm, [a for a in algorithms() if load(a).get("models")],
                               reason="no model presets for")
    name = "study" if preset is None else preset
    if name not in models:
        raise InvalidOption("model", name, sorted(models))
    return dict(models[name])


def atari_epochs(algorithm: str, transitions: int) -> int | None:
    """The study's Atari epoch budget ``int(15000·256/N)`` (at least 1), or None if it has none.

    ``N`` is the dataset's transition count; the study's rule gives about 15,000 gradient
    steps at batch 256 whatever the dataset size.
    """
    rule = load(algorithm).get("atari_epochs")
    if rule is None:
        return None
    if rule != "int(15000*256/transitions)":
        raise ManifestError(f"unknown atari_epochs rule {rule!r} for {algorithm}")
    return max(1, int(15000 * 256 / max(int(transitions), 1)))
