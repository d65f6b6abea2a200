"""One parser of device strings for training, evaluation and loading.

Accepted: ``cpu`` (also ``cpu:0``), ``cuda`` (the first GPU), ``cuda:N`` and ``auto`` (the first
GPU when ``torch.cuda.is_available()``, else the CPU). The result is always d3rlpy's spelling
(``"cpu:0"`` or ``"cuda:N"``), which ``torch.device`` also accepts. Asking for a GPU this machine
does not have (no CUDA, or ``N`` ≥ the number of visible GPUs) is a :class:`DeviceError`
naming the devices that are valid here; nothing falls back silently.

``torch.cuda.is_available()`` and ``device_count()`` query the driver without initializing a
CUDA context, so resolving ``cpu`` or ``auto`` on a CPU-only machine never initializes CUDA.
"""

from __future__ import annotations

import re

from .errors import DeviceError

__all__ = ["DEVICE_HELP", "resolve_device", "valid_devices", "cuda_count"]

#: Help text of every ``--device`` option.
DEVICE_HELP = ("cpu, cuda, cuda:N or auto (CUDA when available, else CPU); default cpu. "
               "A GPU this machine lacks is an error")

_PATTERN = re.compile(r"(cpu|cuda)(?::(\d{1,4}))?")


def cuda_count() -> int:
    """Visible CUDA GPUs (0 without CUDA, or with a CPU-only torch build)."""
    import torch

    if not torch.cuda.is_available():
        return 0
    return int(torch.cuda.device_count())


def valid_devices() -> list[str]:
    """The device strings valid on this machine: ``auto``, ``cpu``, then ``cuda``, ``cuda:N``."""
    n = cuda_count()
    return ["auto", "cpu"] + (["cuda"] if n else []) + [f"cuda:{i}" for i in range(n)]


def resolve_device(text: str | None) -> str:
    """The d3rlpy/torch device string (``"cpu:0"`` or ``"cuda:N"``) for a user's device text.

    Args:
        text: ``cpu``, ``cpu:0``, ``cuda``, ``cuda:N``, ``auto`` (case and surrounding
            spaces ignored); None means ``cpu``.

    Raises:
        DeviceError: not one of those forms, ``cpu:N`` with N ≠ 0, or a CUDA device this
            machine does not have; the message lists the devices valid here.
    """
    if text is None:
        return "cpu:0"
    if not isinstance(text, str):
        raise DeviceError(text, valid_devices(), reason="not a string")
    spec = text.strip().lower()
    if spec == "auto":
        return "cuda:0" if cuda_count() else "cpu:0"
    m = _PATTERN.fullmatch(spec)
    if m is None:
        raise DeviceError(text, valid_devices())
    kind, index = m.group(1), int(m.group(2) or 0)
    if kind == "cpu":
        if index != 0:
            raise DeviceError(text, valid_devices(), reason="there is one CPU device, cpu:0")
        return "cpu:0"
    n = cuda_count()
    if n == 0:
        raise DeviceError(text, valid_devices(),
                          reason="CUDA is not available here (no GPU, or a CPU-only torch build)")
    if index >= n:
        plural = "s" if n > 1 else ""
        raise DeviceError(text, valid_devices(),
                          reason=f"this machine has {n} CUDA device{plural} (cuda:0..cuda:{n - 1})")
    return f"cuda:{index}"
