"""The harness's typed errors (subclasses of jumpstart_zoo's base error and stdlib types)."""

from __future__ import annotations

from typing import Any

from jumpstart_zoo.errors import JumpStartZooError

__all__ = ["ProtocolError", "EnvMismatchError", "UnsafeEnvSpecError", "AuditError", "McapFormatError",
           "VideoError", "ReferencesError"]


class ProtocolError(JumpStartZooError, ValueError):
    """A protocol field (or protocol file) is invalid.

    Attributes:
        field: the offending field.
        value: its value.
    """

    def __init__(self, field: str, value: Any, expected: str):
        self.field = field
        self.value = value
        super().__init__(f"protocol field '{field}' = {value!r} is invalid; expected {expected}")


class EnvMismatchError(JumpStartZooError, RuntimeError):
    """The env the dataset was recorded on cannot be rebuilt at the same version here."""


class UnsafeEnvSpecError(JumpStartZooError, ValueError):
    """A dataset's stored env spec asks for code, kwargs or wrappers this harness does not allow.

    The env is always built from the locally registered spec; only allow-listed fields of the
    dataset's spec are applied (see :mod:`eval_harness.spec_allowlist`).

    Attributes:
        field: the offending field (``entry_point``, ``kwargs.<name>``, ``additional_wrappers[i]``).
        value: the value the dataset stores.
        allowed: what is allowed there.
    """

    def __init__(self, field: str, value: Any, allowed: str, source: str = "the dataset's env spec"):
        self.field = field
        self.value = value
        self.allowed = allowed
        shown = repr(value)
        shown = shown if len(shown) <= 120 else shown[:117] + "..."
        super().__init__(f"{source}: field '{field}' = {shown} is not allowed; {allowed}")


class ReferencesError(JumpStartZooError, ValueError):
    """No comparable reference returns: the message says which one and why."""


class McapFormatError(JumpStartZooError, ValueError):
    """A file is not an MCAP evaluation log (not MCAP, truncated, or missing records)."""


class AuditError(JumpStartZooError, ValueError):
    """An evaluation log does not support the result it claims.

    Attributes:
        problems: one line per mismatch, naming the episode (or file).
    """

    def __init__(self, path: str, problems: list[str]):
        self.path = path
        self.problems = problems
        shown = "; ".join(problems[:5]) + (f"; ... {len(problems) - 5} more" if len(problems) > 5 else "")
        super().__init__(f"audit of {path} failed: {shown}")


class VideoError(JumpStartZooError, ValueError):
    """A ``--video`` request that cannot be met (bad option value, output folder, GL back-end).

    Attributes:
        option: the option or setting at fault (``--video-episodes``, ``--video``, ``MUJOCO_GL``).
        value: the value given.
        expected: what is valid there.
    """

    def __init__(self, option: str, value: Any, expected: str):
        self.option = option
        self.value = value
        self.expected = expected
        shown = repr(value) if not isinstance(value, str) else f"'{value}'"
        shown = shown if len(shown) <= 120 else shown[:117] + "..."
        super().__init__(f"{option} {shown} is invalid; expected {expected}")
