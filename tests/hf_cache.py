"""Lay a local zoo out as a Hugging Face cache snapshot, exactly as huggingface_hub stores one.

``<cache>/models--<org>--<name>/blobs/<sha256>`` holds each file's bytes once;
``snapshots/<commit>/<path>`` are relative symlinks to the blobs; ``refs/<branch or tag>`` holds
the commit hash. With ``HF_HUB_OFFLINE=1`` huggingface_hub resolves revisions and files from
this layout alone.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path


def mirror_zoo(zoo: Path, cache: Path, repo_id: str, commit: str, refs: list[str]) -> Path:
    from jumpstart_zoo.manifest.delta import is_delta_zoo, log_for

    if is_delta_zoo(zoo):  # what a maintainer runs before uploading: `jumpstart-zoo compact`
        log_for(zoo).compact()
    org, name = repo_id.split("/")
    repo = cache / f"models--{org}--{name}"
    (repo / "blobs").mkdir(parents=True, exist_ok=True)
    snap = repo / "snapshots" / commit
    for path in sorted(zoo.rglob("*")):
        rel = path.relative_to(zoo)
        if not path.is_file() or rel.parts[0].startswith("."):
            continue
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        blob = repo / "blobs" / digest
        if not blob.exists():
            shutil.copyfile(path, blob)
        link = snap / rel
        link.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(os.path.relpath(blob, link.parent), link)
    (repo / "refs").mkdir(exist_ok=True)
    for ref in refs:
        (repo / "refs" / ref).parent.mkdir(parents=True, exist_ok=True)
        (repo / "refs" / ref).write_text(commit)
    return repo
