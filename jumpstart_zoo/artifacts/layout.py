"""Where a published policy's files live inside a zoo: content-addressed, immutable folders.

A policy's folder is ``policies/<algorithm>/<dataset>/<selector>/<digest>``, the digest the
first 32 hex characters of the sha256 over its four files' sha256 (model, config, provenance,
card, in that order; then the optional ``preview.mp4``'s when the folder has one). The path is
therefore a function of the manifest row alone: a reader checks
a row's ``artifact_path`` against it before touching the disk, and a publish that changes a
byte writes a new folder instead of rewriting the old one — the manifest commit is the only
moment the id changes meaning. Zoos written before this layout have ``.../<selector>`` folders;
those paths stay valid for reading (:func:`canonical_paths`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

__all__ = ["POLICIES_DIR", "DIGEST_CHARS", "artifact_digest", "artifact_path", "legacy_path",
           "canonical_paths"]

POLICIES_DIR = "policies"
DIGEST_CHARS = 32
_FILES_ORDER = ("model", "config", "provenance", "card")


def artifact_digest(hashes: Mapping[str, str]) -> str:
    """Folder digest of a policy from ``{"model": sha256, "config": ..., "provenance": ..., "card": ...}``.

    A ``"preview"`` hash (the optional rollout preview) joins the digest when it is set, so
    folders without one keep the digest they always had.
    """
    text = "\n".join(f"{short}={hashes[short]}" for short in _FILES_ORDER)
    if hashes.get("preview"):
        text += f"\npreview={hashes['preview']}"
    return hashlib.sha256(text.encode("ascii")).hexdigest()[:DIGEST_CHARS]


def artifact_path(policy_id: str, hashes: Mapping[str, str]) -> str:
    """``policies/<policy id>/<digest>``, relative to the zoo root."""
    return f"{POLICIES_DIR}/{policy_id}/{artifact_digest(hashes)}"


def legacy_path(policy_id: str) -> str:
    """The folder of a policy in zoos written before content addressing."""
    return f"{POLICIES_DIR}/{policy_id}"


def canonical_paths(policy_id: str, hashes: Mapping[str, str]) -> tuple[str, str]:
    """The two paths a manifest row may name for its id: content-addressed, legacy."""
    return artifact_path(policy_id, hashes), legacy_path(policy_id)
