"""Accept a submission: validate every part, store the blobs, queue its evaluation — or refuse it whole.

A submission is a policy as separate parts, never an archive and never a pickle (:data:`PARTS`):
``model.safetensors``, ``config.json``, ``provenance.json``, optionally ``claimed.json`` (the
results the submitter claims) and a ``title``. Before anything is stored:

- sizes are capped while the body streams in (:mod:`.multipart`);
- the safetensors header is parsed by us (:mod:`.safetensors_header`): dtypes, tensor count,
  contiguous in-bounds offsets; its ``config_sha256`` must be the sha256 of ``config.json``;
- ``config.json`` and ``provenance.json`` are checked against the artifact schemas
  (:func:`jumpstart_zoo.artifacts.files.validate_config` / ``validate_provenance``): a known
  algorithm and backend, a catalog dataset whose action space the config's matches;
- the header's tensor names and shapes are those of the networks the config describes: the
  backend builds them on torch's ``meta`` device (shapes only, no memory, whatever size the
  config asks for) and compares (:meth:`~jumpstart_zoo.backends.base.Backend.check_shapes`);
- ``claimed.json`` is ``{"normalized_score": number, ...}`` with only the keys of :data:`CLAIM_KEYS`.

The weights' bytes are loaded only in the worker's sandboxed child. Then one transaction takes a
use of the token's hourly limit (its row locked: :func:`~jumpstart_site.auth.hold_quota`), inserts
the submission and its PENDING job and moves the three parts into the content-addressed store; a
refusal (limit used up, token revoked meanwhile) stores nothing. The same three parts submitted
again return the first submission (``duplicate``, not counted), also under concurrency (the parts'
hashes are a unique key).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError as DbIntegrityError
from sqlalchemy.orm import Session

from jumpstart_zoo import catalog
from jumpstart_zoo.artifacts.files import parse_json, validate_config, validate_provenance
from jumpstart_zoo.errors import ArtifactError, JumpStartZooError
from jumpstart_zoo.hashing import sha256_bytes

from ..auth import TokenInfo, check_rate, hold_quota
from ..errors import InvalidSubmission
from ..store.models import Job, JobState, Submission
from .blobs import BlobStore
from .multipart import PartSpec, Upload
from .safetensors_header import check_header

__all__ = ["MODEL_MAX_BYTES", "JSON_MAX_BYTES", "PARTS", "CLAIM_KEYS", "Accepted", "part_specs",
           "accept"]

MODEL_MAX_BYTES = 256 * 2**20   # the study's largest policies (Diffusion, 16M params) are ~70 MB
JSON_MAX_BYTES = 1 * 2**20
CLAIM_MAX_BYTES = 64 * 2**10
TITLE_MAX = 200
#: The parts a submission may have.
PARTS = ("model.safetensors", "config.json", "provenance.json", "claimed.json", "title")
CLAIM_KEYS = {"normalized_score": "number", "return_mean": "number", "return_std": "number",
              "n_episodes": "integer", "protocol": "string", "note": "string"}


def part_specs(model_max_bytes: int = MODEL_MAX_BYTES, *, form: bool = False) -> dict[str, PartSpec]:
    """The allowed parts and their caps (a form adds its token and CSRF fields)."""
    specs = {"model.safetensors": PartSpec(model_max_bytes),
             "config.json": PartSpec(JSON_MAX_BYTES),
             "provenance.json": PartSpec(JSON_MAX_BYTES),
             "claimed.json": PartSpec(CLAIM_MAX_BYTES, required=False),
             "title": PartSpec(4 * TITLE_MAX, is_file=False, required=False)}
    if form:
        specs["token"] = PartSpec(200, is_file=False, required=False)
        specs["csrf"] = PartSpec(200, is_file=False, required=False)
    return specs


@dataclass(frozen=True)
class Accepted:
    """The stored submission: its id, job id, whether it was a duplicate, algorithm and dataset."""

    submission_id: int
    job_id: int | None
    duplicate: bool
    algorithm: str
    dataset: str


def _json_part(upload: Upload, name: str) -> Any:
    try:
        return parse_json(upload.parts[name].read(), name)
    except ArtifactError as exc:
        raise InvalidSubmission(name, str(exc).split(": ", 1)[-1]) from None


def _claim(doc: Any) -> dict[str, Any]:
    if not isinstance(doc, dict):
        raise InvalidSubmission("claimed.json", "must be a JSON object")
    unknown = sorted(set(doc) - set(CLAIM_KEYS))
    if unknown:
        raise InvalidSubmission("claimed.json", f"unknown key {unknown[0][:60]!r}", sorted(CLAIM_KEYS))
    if "normalized_score" not in doc:
        raise InvalidSubmission("claimed.json", "needs normalized_score")
    for key, kind in CLAIM_KEYS.items():
        v = doc.get(key)
        if v is None:
            continue
        ok = {"number": isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
              "integer": isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 10**7,
              "string": isinstance(v, str) and len(v) <= 1000}[kind]
        if not ok:
            raise InvalidSubmission("claimed.json", f"{key} must be a finite {kind}"
                                    + (" of at most 1000 characters" if kind == "string" else ""))
    return dict(doc)


def _title(upload: Upload) -> str:
    title = " ".join(upload.text("title").split())
    if len(title) > TITLE_MAX or not title.isprintable():
        raise InvalidSubmission("title", f"at most {TITLE_MAX} printable characters")
    return title


_TORCH_DTYPES = {"F64": "float64", "F32": "float32", "F16": "float16", "BF16": "bfloat16", "I64": "int64",
                 "I32": "int32", "I16": "int16", "I8": "int8", "U8": "uint8", "BOOL": "bool"}


def _check_shapes(config: dict[str, Any], tensors: list[Any]) -> None:
    """The header's tensors against the networks the config describes, built on torch's meta device.

    The header check bounded every dimension and element count first
    (:data:`~.safetensors_header.MAX_ELEMENTS`), so no stride computation can overflow; any
    failure here is still the submission's fault (a config whose networks cannot be built, shapes
    torch refuses) and is refused as 422, never a server error.

    Raises:
        InvalidSubmission: names what did not match or could not be built.
    """
    import torch

    from jumpstart_zoo.backends import get_backend

    try:
        meta = {t.name: torch.empty(t.shape, dtype=getattr(torch, _TORCH_DTYPES[t.dtype]), device="meta")
                for t in tensors}
        get_backend(config["backend"]).check_shapes(config, meta)
    except ArtifactError as exc:
        raise InvalidSubmission("model.safetensors", str(exc).split(": ", 1)[-1]) from None
    except Exception as exc:  # noqa: BLE001 - torch's refusals, a config the backend cannot build
        why = " ".join(str(exc).split())[:200] or type(exc).__name__
        raise InvalidSubmission("model.safetensors", f"its tensor shapes could not be checked against "
                                                     f"config.json ({type(exc).__name__}: {why})") from None


def validate(upload: Upload) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any] | None, str]:
    """Check every part of an upload (nothing is stored).

    Returns:
        ``(config, provenance, claimed or None, title)``.

    Raises:
        InvalidSubmission: names the part and what is wrong.
    """
    model = upload.parts["model.safetensors"]
    assert model.path is not None
    tensors, meta = check_header(model.path, model.size)
    config = _json_part(upload, "config.json")
    provenance = _json_part(upload, "provenance.json")
    try:
        config = validate_config(config, "config.json")
    except ArtifactError as exc:
        raise InvalidSubmission("config.json", str(exc).split(": ", 1)[-1]) from None
    try:
        provenance = validate_provenance(provenance, "provenance.json")
    except ArtifactError as exc:
        raise InvalidSubmission("provenance.json", str(exc).split(": ", 1)[-1]) from None
    if meta.get("config_sha256") != sha256_bytes(upload.parts["config.json"].read()):
        raise InvalidSubmission("model.safetensors", "its header's config_sha256 is not the sha256 of "
                                                     "the config.json sent with it")
    if meta.get("backend") not in (None, config["backend"]):
        raise InvalidSubmission("model.safetensors", f"written by backend {meta['backend'][:40]!r} "
                                                     f"but config.json says {config['backend']!r}")
    entry = catalog.get(provenance["dataset"]["name"])
    kind = "discrete" if config["action_space"]["type"] == "discrete" else "continuous"
    if kind != entry.action_space:
        raise InvalidSubmission("config.json", f"a {kind}-action policy for {entry.dataset}, whose "
                                               f"actions are {entry.action_space}")
    _check_shapes(config, tensors)
    claimed = _claim(_json_part(upload, "claimed.json")) if "claimed.json" in upload.parts else None
    return config, provenance, claimed, _title(upload)


def accept(session_factory: Any, blobs: BlobStore, upload: Upload, token: TokenInfo,
           protocol_id: str) -> Accepted:
    """Validate; then, in one transaction, take a use of the token's limit, insert, store the blobs.

    The same three parts sent before return the first submission (not counted against the
    limit). Otherwise the inserting transaction starts with :func:`~jumpstart_site.auth.hold_quota`
    (the token's row locked: the hourly count and the insert are one step, however many
    requests of the token arrive at once), inserts the submission and its PENDING job, moves the
    already re-hashed parts into the blob store and commits; a refusal rolls it all back.

    Args:
        session_factory: a callable returning a new SQLAlchemy Session (``sessionmaker``).
        blobs: the content-addressed store.
        upload: the received parts (their temporary files are consumed).
        token: the submitter's authenticated token (rate-limited here).
        protocol_id: the site's official protocol the job evaluates under.

    Raises:
        InvalidSubmission, RateLimited, Unauthorized (revoked meanwhile): nothing is stored.
    """
    config, provenance, claimed, title = validate(upload)
    ds = catalog.get(provenance["dataset"]["name"]).dataset
    shas = {name: upload.parts[name].sha256
            for name in ("model.safetensors", "config.json", "provenance.json")}
    with session_factory() as s:
        existing = _existing(s, shas)
        if existing is not None:
            return existing
        check_rate(s, token)  # cheap refusal before hashing; hold_quota below decides
    paths = {}
    try:
        for name, sha in shas.items():  # outside the lock: hashing 256 MiB takes a while
            path = upload.parts[name].path
            assert path is not None
            blobs.check_file(path, sha)
            paths[name] = path
    except JumpStartZooError:
        raise InvalidSubmission("request", "an uploaded part changed while it was stored") from None
    try:
        with session_factory() as s, s.begin():
            now = hold_quota(s, token)
            sub = Submission(token_id=token.id, algorithm=config["algorithm"], dataset=ds, title=title,
                             model_sha256=shas["model.safetensors"],
                             model_size=upload.parts["model.safetensors"].size,
                             config_sha256=shas["config.json"], provenance_sha256=shas["provenance.json"],
                             claimed=claimed or _provenance_claim(provenance), created_at=now)
            s.add(sub)
            s.flush()  # the parts' unique key: a concurrent copy of these parts fails here
            job = Job(submission_id=sub.id, protocol_id=protocol_id, state=JobState.PENDING)
            s.add(job)
            s.flush()
            for name, sha in shas.items():  # content-addressed: a blob already there is kept
                blobs.put_file(paths[name], sha, checked=True)
            return Accepted(sub.id, job.id, False, sub.algorithm, ds)
    except DbIntegrityError:  # the same parts arrived concurrently: the other insert won
        with session_factory() as s:
            existing = _existing(s, shas)
        if existing is None:
            raise
        return existing


def _provenance_claim(provenance: dict[str, Any]) -> dict[str, Any] | None:
    ev = provenance.get("evaluation")
    if not isinstance(ev, dict) or ev.get("normalized_score") is None:
        return None
    return {"normalized_score": ev["normalized_score"], "return_mean": ev.get("return_mean"),
            "protocol": ev.get("protocol_id"), "note": "from provenance.json's evaluation"}


def _existing(s: Session, shas: dict[str, str]) -> Accepted | None:
    sub = s.scalars(select(Submission).where(
        Submission.model_sha256 == shas["model.safetensors"],
        Submission.config_sha256 == shas["config.json"],
        Submission.provenance_sha256 == shas["provenance.json"])).first()
    if sub is None:
        return None
    job = s.scalars(select(Job.id).where(Job.submission_id == sub.id).order_by(Job.id)).first()
    return Accepted(sub.id, job, True, sub.algorithm, sub.dataset)
