"""Artifact downloads: the bytes of a listed file, verified, found only through the registry.

The URL names a policy id (parsed by the id grammar) and one of the four artifact file names;
the folder comes from the manifest row, which must be the canonical folder of its id
(:func:`~jumpstart_zoo.manifest.validate.check_row_path`); the file is read within the root's
checks (no symlink, a regular file of exactly the recorded size) and compared with the recorded
sha256 before a byte is sent. No part of the URL is ever joined to a path.
"""

from __future__ import annotations

from dataclasses import dataclass

from jumpstart_zoo.errors import ArtifactError, IntegrityError
from jumpstart_zoo.hashing import sha256_bytes
from jumpstart_zoo.ids import PolicyId
from jumpstart_zoo.manifest.schema import ARTIFACT_FILES
from jumpstart_zoo.manifest.validate import check_row_path
from jumpstart_zoo.registry.registry import Registry

__all__ = ["VerifiedFile", "read_verified", "MEDIA_TYPES"]

MEDIA_TYPES = {"model.safetensors": "application/octet-stream", "config.json": "application/json",
               "provenance.json": "application/json", "README.md": "text/markdown; charset=utf-8"}
_SHORT = {name: short for short, name in ARTIFACT_FILES.items()}
_RETRIES = 3  # a publish may replace the manifest (and collect the old folder) mid-read


@dataclass(frozen=True)
class VerifiedFile:
    """A file's bytes with the id and sha256 they were checked against."""

    policy_id: str
    name: str
    sha256: str
    data: bytes


def read_verified(registry: Registry, pid: PolicyId, name: str) -> VerifiedFile:
    """The verified bytes of artifact file ``name`` of policy ``pid`` (aliases resolve).

    Args:
        registry: the site's zoo.
        pid: a parsed policy id.
        name: one of the four artifact file names (checked by the caller,
            :func:`jumpstart_site.params.artifact_name`).

    Raises:
        PolicyNotFound: no such (published) policy.
        IntegrityError: the bytes differ from the recorded sha256; nothing is sent.
        ArtifactError: the file is missing, not regular, or of another size.
    """
    short = _SHORT[name]
    for attempt in range(_RETRIES):
        key = registry.root.stat_key()
        row = registry.resolve(pid)
        path = check_row_path(row, registry.url)
        try:
            data = registry.root.read_file(path, name, int(row[f"{short}_size"]))
        except ArtifactError:
            if attempt == _RETRIES - 1 or registry.root.stat_key() == key:
                raise
            continue
        expected = row[f"{short}_sha256"]
        actual = sha256_bytes(data)
        if actual != expected:
            raise IntegrityError(f"{registry.url}/{path}/{name}", expected, actual)
        return VerifiedFile(row["policy_id"], name, expected, data)
    raise AssertionError("unreachable")  # pragma: no cover
