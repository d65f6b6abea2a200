"""Every exception the library raises on bad input or bad data.

Each class subclasses a standard-library type as well as :class:`JumpStartZooError`, so
callers can catch broadly (``except ValueError``) or narrowly (``except InvalidPolicyId``).
Every exception carries the offending value as an attribute and, where there is a finite set
of valid values, the closest valid choices.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence

__all__ = [
    "JumpStartZooError",
    "InvalidPolicyId",
    "PolicyNotFound",
    "DatasetNotFound",
    "UnknownAlgorithm",
    "IntegrityError",
    "ArtifactError",
    "ManifestError",
    "PolicyExists",
    "ZooNotFound",
    "RevisionNotFound",
    "UnsafePickleError",
    "ReleaseImportError",
    "DependencyNotInstalled",
    "SpaceMismatchError",
    "InvalidOption",
    "DatasetError",
    "ZooLocked",
    "DeviceError",
    "InvalidOutputPath",
    "close_matches",
]


def close_matches(value: str, choices: Iterable[str], n: int = 3) -> list[str]:
    """Return up to ``n`` of ``choices`` closest to ``value`` (difflib ratio >= 0.6)."""
    return difflib.get_close_matches(value, list(choices), n=n, cutoff=0.6)


def _hint(value: str, choices: Sequence[str], *, show_all_below: int = 12) -> str:
    """A "did you mean" sentence, or the full list when it is short."""
    near = close_matches(value, choices)
    if near:
        return "did you mean " + " or ".join(f"'{c}'" for c in near) + "?"
    if len(choices) <= show_all_below:
        return "valid choices: " + ", ".join(f"'{c}'" for c in choices)
    return f"{len(choices)} valid choices; run `jumpstart-zoo list` or see manifests/datasets.csv"


class JumpStartZooError(Exception):
    """Base class of every error this package raises deliberately."""


class InvalidPolicyId(JumpStartZooError, ValueError):
    """A policy id does not follow ``<algorithm>/<dataset>/<selector>[@<revision>]``.

    Attributes:
        value: the id as given.
        part: which part is wrong (``"id"``, ``"algorithm"``, ``"dataset"``, ``"selector"``,
            ``"revision"``).
        choices: the closest valid names for that part (may be empty).
    """

    def __init__(self, value: str, part: str, reason: str, choices: Sequence[str] = ()):
        self.value = value
        self.part = part
        self.choices = list(choices)
        super().__init__(f"invalid policy id '{value}': {reason}")


class PolicyNotFound(JumpStartZooError, LookupError):
    """A well-formed policy id has no row in the zoo's manifest.

    Attributes:
        policy_id: the id looked up.
        zoo: the zoo root searched.
        suggestions: ids in the zoo closest to the one asked for.
    """

    def __init__(self, policy_id: str, zoo: str, suggestions: Sequence[str] = (), reason: str = ""):
        self.policy_id = policy_id
        self.zoo = zoo
        self.suggestions = list(suggestions)
        msg = f"no policy '{policy_id}' in zoo {zoo}"
        if reason:
            msg += f" ({reason})"
        if self.suggestions:
            msg += "; did you mean " + " or ".join(f"'{s}'" for s in self.suggestions) + "?"
        super().__init__(msg)

    def __str__(self) -> str:  # LookupError would otherwise repr() the message
        return str(self.args[0])


class DatasetNotFound(JumpStartZooError, LookupError):
    """A dataset short name or Minari id is not in the dataset catalog."""

    def __init__(self, value: str, choices: Sequence[str]):
        self.value = value
        self.choices = close_matches(value, choices)
        super().__init__(f"unknown dataset '{value}'; {_hint(value, choices)}")

    def __str__(self) -> str:
        return str(self.args[0])


class UnknownAlgorithm(JumpStartZooError, ValueError):
    """An algorithm name is not one of the study's algorithms, or has no backend here."""

    def __init__(self, value: str, choices: Sequence[str], reason: str = "unknown algorithm",
                 *, list_all: bool = False):
        self.value = value
        self.choices = list(choices)
        hint = _hint(value, choices)
        if list_all and not hint.startswith("valid choices"):
            hint += " valid: " + ", ".join(f"'{c}'" for c in self.choices)
        super().__init__(f"{reason} '{value}'; {hint}")


class InvalidOption(JumpStartZooError, ValueError):
    """An option (search, executor, metric, format, ...) is not one of its valid values.

    Attributes:
        option: the option's name, e.g. ``"executor"``.
        value: the value given.
        choices: the valid values.
    """

    def __init__(self, option: str, value: object, choices: Sequence[str], reason: str = ""):
        self.option = option
        self.value = value
        self.choices = list(choices)
        msg = f"invalid {option} {value!r}"
        if reason:
            msg += f" ({reason})"
        super().__init__(msg + "; valid: " + ", ".join(f"'{c}'" for c in self.choices))


class IntegrityError(JumpStartZooError, ValueError):
    """A file's sha256 (or size) differs from what the manifest records; the file is not used.

    Attributes:
        path: the file that failed verification.
        expected: the recorded sha256.
        actual: the sha256 of the bytes on disk.
    """

    def __init__(self, path: str, expected: str, actual: str, detail: str | None = None):
        self.path = path
        self.expected = expected
        self.actual = actual
        detail = detail or f"sha256 is {actual}, the manifest records {expected}"
        super().__init__(
            f"integrity check failed for {path}: {detail}; "
            "the file was modified or corrupted and will not be used"
        )


class ArtifactError(JumpStartZooError, ValueError):
    """An artifact folder or one of its JSON files is malformed or incomplete.

    Attributes:
        path: the folder or file at fault.
    """

    def __init__(self, path: str, reason: str):
        self.path = path
        super().__init__(f"bad artifact {path}: {reason}")


class ManifestError(JumpStartZooError, ValueError):
    """A manifest is unreadable, of an unknown schema version, or a row fails validation."""


class DatasetError(JumpStartZooError, ValueError):
    """A local Minari dataset's files are malformed, oversized or inconsistent; it is not used.

    Attributes:
        dataset: the Minari id.
        path: the file at fault.
    """

    def __init__(self, dataset: str, path: str, reason: str):
        self.dataset = dataset
        self.path = path
        super().__init__(f"dataset {dataset} ({path}): {reason}")


class ZooLocked(JumpStartZooError, TimeoutError):
    """Another writer held the zoo's lock longer than the timeout; nothing was written.

    Attributes:
        zoo: the zoo folder.
        timeout: seconds waited.
    """

    def __init__(self, zoo: str, timeout: float):
        self.zoo = zoo
        self.timeout = timeout
        super().__init__(f"zoo {zoo} is locked by another writer (waited {timeout:g} s for "
                         f"{zoo}/.zoo.lock); try again when it finishes")

    def __str__(self) -> str:
        return str(self.args[0])


class PolicyExists(JumpStartZooError, FileExistsError):
    """Publishing would overwrite a policy id that is already in the zoo."""

    def __init__(self, policy_id: str, zoo: str, reason: str = ""):
        self.policy_id = policy_id
        self.zoo = zoo
        self.reason = reason
        super().__init__(
            f"policy '{policy_id}' is already published in {zoo}; "
            + (reason if reason else "pass overwrite=True (CLI: --overwrite) to replace it")
        )

    def __str__(self) -> str:
        return str(self.args[0])


class ZooNotFound(JumpStartZooError, LookupError):
    """A zoo root does not exist or holds no manifest (and is not to be created)."""

    def __init__(self, zoo: str, reason: str):
        self.zoo = zoo
        super().__init__(f"zoo {zoo}: {reason}")

    def __str__(self) -> str:
        return str(self.args[0])


class RevisionNotFound(JumpStartZooError, LookupError):
    """A revision was asked of a zoo that does not have it (or cannot have revisions)."""

    def __init__(self, revision: str, zoo: str, reason: str):
        self.revision = revision
        self.zoo = zoo
        super().__init__(f"revision '{revision}' of zoo {zoo}: {reason}")

    def __str__(self) -> str:
        return str(self.args[0])


class UnsafePickleError(JumpStartZooError, ValueError):
    """A pickle (e.g. a JumpStart ``.d3`` file) asks for a global outside the allow-list.

    Attributes:
        path: the file refused.
        global_name: the ``module.name`` it tried to load.
    """

    def __init__(self, path: str, global_name: str, allowed: Sequence[str]):
        self.path = path
        self.global_name = global_name
        super().__init__(
            f"refusing to unpickle {path}: it references '{global_name}', which is not one of "
            f"the allowed types ({', '.join(allowed)}); the file may execute code and was not loaded"
        )


class ReleaseImportError(JumpStartZooError, ValueError):
    """The JumpStart release (SQLite + ``.d3`` files) has a missing table, column or file."""


class DependencyNotInstalled(JumpStartZooError, ImportError):
    """An optional heavy dependency is missing; the message gives the pip command."""

    def __init__(self, package: str, purpose: str):
        self.package = package
        super().__init__(f"{purpose} needs '{package}': pip install {package}")


class SpaceMismatchError(JumpStartZooError, ValueError):
    """An observation batch (or env) does not match the policy's observation/action space.

    Attributes:
        expected: the shape (or space) the policy needs.
        actual: what it was given.
    """

    def __init__(self, expected: object, actual: object, reason: str):
        self.expected = expected
        self.actual = actual
        super().__init__(f"{reason}: expected {expected}, got {actual}")


class DeviceError(JumpStartZooError, ValueError):
    """A device string is malformed, or names a device this machine does not have.

    Attributes:
        value: the device as given.
        choices: the devices valid on this machine (``auto``, ``cpu``, and ``cuda``/``cuda:N``
            for each visible GPU).
    """

    def __init__(self, value: object, choices: Sequence[str], reason: str = "not a device name"):
        self.value = value
        self.choices = list(choices)
        super().__init__(f"device {value!r}: {reason}; valid on this machine: "
                         + ", ".join(f"'{c}'" for c in self.choices))


class InvalidOutputPath(JumpStartZooError, ValueError):
    """A figure (or other output) cannot be written where it was asked; nothing was written.

    Attributes:
        path: the path as given.
        reason: what is wrong with it.
        choices: the accepted forms (e.g. the suffixes a figure path may end with).
    """

    def __init__(self, path: object, reason: str, choices: Sequence[str] = ()):
        self.path = path
        self.reason = reason
        self.choices = list(choices)
        msg = f"cannot write to {str(path)!r}: {reason}"
        if self.choices:
            msg += "; valid: " + ", ".join(self.choices)
        super().__init__(msg)
