"""The data of the contribution pages: submissions with their jobs, results with tiers and flags.

Tiers (:class:`~jumpstart_site.store.models.Tier`): ``verified`` (this site's harness measured
it), ``imported`` (a score from the study's release), ``claimed`` (only its submitter says so).
A verified result whose policy is published is also a row of the zoo's ``evaluations.parquet``.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from .errors import InvalidQuery, NotFound
from .store.models import Flag, Job, JobState, Submission, Tier, VerifiedResult

__all__ = ["submission", "submissions", "results", "tier_of", "policy_tier", "STATES", "TIER_RANK",
           "count_submissions", "count_results"]

STATES = tuple(s.value for s in JobState)
_MAX_LIST = 500
#: How listings order the tiers: verified, imported, claimed (an SQL expression).
TIER_RANK = case({Tier.VERIFIED.value: 0, Tier.IMPORTED.value: 1}, value=VerifiedResult.tier, else_=2)


def _iso(t: dt.datetime | None) -> str | None:
    """ISO 8601 with a time zone: the store keeps UTC (SQLite hands it back without its zone)."""
    if t is None:
        return None
    return (t if t.tzinfo is not None else t.replace(tzinfo=dt.UTC)).isoformat()


def _job(j: Job) -> dict[str, Any]:
    return {"id": j.id, "state": str(j.state), "reason": j.reason, "protocol_id": j.protocol_id,
            "attempts": j.attempts, "worker_id": j.worker_id, "created_at": _iso(j.created_at),
            "claimed_at": _iso(j.claimed_at), "heartbeat_at": _iso(j.heartbeat_at),
            "finished_at": _iso(j.finished_at)}


def _flags(s: Session, result_ids: list[int]) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = {}
    if result_ids:
        for f in s.scalars(select(Flag).where(Flag.result_id.in_(result_ids), Flag.cleared_at.is_(None))
                           .order_by(Flag.id)):
            out.setdefault(f.result_id, []).append({"id": f.id, "reason": f.reason,
                                                    "created_at": _iso(f.created_at)})
    return out


def _result(r: VerifiedResult, flags: dict[int, list[dict[str, Any]]]) -> dict[str, Any]:
    return {"id": r.id, "tier": str(r.tier), "policy_id": r.policy_id, "algorithm": r.algorithm,
            "dataset": r.dataset, "protocol_id": r.protocol_id, "normalized_score": r.normalized_score,
            "return_mean": r.return_mean, "return_std": r.return_std, "n_episodes": r.n_episodes,
            "returns": r.returns, "submission_id": r.submission_id, "job_id": r.job_id,
            "created_at": _iso(r.created_at), "flags": flags.get(r.id, [])}


def submission(s: Session, submission_id: int) -> dict[str, Any]:
    """One submission: its parts' hashes, claims, every job and every result.

    Raises:
        NotFound: no such submission.
    """
    sub = s.get(Submission, submission_id)
    if sub is None:
        raise NotFound("submission", str(submission_id))
    jobs = list(s.scalars(select(Job).where(Job.submission_id == sub.id).order_by(Job.id)))
    rows = list(s.scalars(select(VerifiedResult).where(VerifiedResult.submission_id == sub.id)
                          .order_by(VerifiedResult.id)))
    flags = _flags(s, [r.id for r in rows])
    latest = jobs[-1] if jobs else None
    verified = [_result(r, flags) for r in rows if r.tier == Tier.VERIFIED]
    return {"id": sub.id, "title": sub.title, "algorithm": sub.algorithm, "dataset": sub.dataset,
            "created_at": _iso(sub.created_at), "claimed": sub.claimed,
            "files": {"model.safetensors": {"sha256": sub.model_sha256, "size": sub.model_size},
                      "config.json": {"sha256": sub.config_sha256},
                      "provenance.json": {"sha256": sub.provenance_sha256}},
            "state": str(latest.state) if latest else None, "reason": latest.reason if latest else "",
            "jobs": [_job(j) for j in jobs], "results": [_result(r, flags) for r in rows],
            "tier": "verified" if verified else "claimed",
            "policy_id": verified[-1]["policy_id"] if verified else None,
            "verified_score": verified[-1]["normalized_score"] if verified else None}


def _submissions_query(state: str | None) -> Any:
    if state is not None and state not in STATES:
        raise InvalidQuery("state", state, "not a job state", STATES)
    latest = (select(Job.submission_id, func.max(Job.id).label("job_id"))
              .group_by(Job.submission_id).subquery())
    q = (select(Submission, Job).join(latest, latest.c.submission_id == Submission.id)
         .join(Job, Job.id == latest.c.job_id))
    return q if state is None else q.where(Job.state == state)


def count_submissions(s: Session, state: str | None = None) -> int:
    """How many submissions :func:`submissions` would list with no limit."""
    return int(s.scalar(select(func.count()).select_from(_submissions_query(state).subquery())) or 0)


def submissions(s: Session, state: str | None = None, limit: int = 100,
                offset: int = 0) -> list[dict[str, Any]]:
    """The newest submissions with their latest job's state (optionally only one state)."""
    if not 1 <= limit <= _MAX_LIST:
        raise InvalidQuery("limit", limit, f"an integer in 1..{_MAX_LIST}")
    q = _submissions_query(state).order_by(Submission.id.desc()).limit(limit).offset(max(0, offset))
    out = []
    for sub, job in s.execute(q):
        best = s.scalars(select(VerifiedResult).where(VerifiedResult.submission_id == sub.id,
                                                      VerifiedResult.tier == Tier.VERIFIED)
                         .order_by(VerifiedResult.id.desc())).first()
        claim = (sub.claimed or {}).get("normalized_score")
        out.append({"id": sub.id, "title": sub.title, "algorithm": sub.algorithm, "dataset": sub.dataset,
                    "state": str(job.state), "reason": job.reason, "claimed_score": claim,
                    "verified_score": None if best is None else best.normalized_score,
                    "policy_id": None if best is None else best.policy_id,
                    "tier": "verified" if best is not None else "claimed",
                    "created_at": _iso(sub.created_at)})
    return out


def _results_query(dataset: str | None, tier: str | None) -> Any:
    tiers = tuple(t.value for t in Tier)
    if tier is not None and tier not in tiers:
        raise InvalidQuery("tier", tier, "not a tier", tiers)
    q = select(VerifiedResult)
    if dataset is not None:
        q = q.where(VerifiedResult.dataset == dataset)
    return q if tier is None else q.where(VerifiedResult.tier == tier)


def count_results(s: Session, dataset: str | None = None, tier: str | None = None) -> int:
    """How many results :func:`results` would list with no limit."""
    return int(s.scalar(select(func.count()).select_from(_results_query(dataset, tier).subquery())) or 0)


def results(s: Session, dataset: str | None = None, tier: str | None = None, limit: int = _MAX_LIST,
            offset: int = 0) -> list[dict[str, Any]]:
    """Every result in the store (``limit`` from ``offset``, at most 500), flagged ones with their reasons.

    Ranked by tier first — verified, then imported, then claimed — and by score within a tier,
    so no claimed score, however high, is listed above a measured one (nor can claims push the
    verified rows out of the 500).
    """
    q = _results_query(dataset, tier)
    rows = list(s.scalars(q.order_by(TIER_RANK, VerifiedResult.normalized_score.desc().nulls_last(),
                                     VerifiedResult.id).limit(min(limit, _MAX_LIST)).offset(max(0, offset))))
    flags = _flags(s, [r.id for r in rows])
    return [_result(r, flags) for r in rows]


def tier_of(row_protocol_id: str | None, verified: bool) -> str:
    """A zoo policy's tier (``verified``, ``imported`` or ``claimed``).

    ``verified`` when this site's harness measured it under the site's protocol, ``imported``
    when its manifest score is the study's release's, else ``claimed`` (a score recorded where
    it was trained).
    """
    from jumpstart_zoo.importer.release import RELEASE_PROTOCOL_ID

    if verified:
        return Tier.VERIFIED.value
    if row_protocol_id == RELEASE_PROTOCOL_ID:
        return Tier.IMPORTED.value
    return Tier.CLAIMED.value


def policy_tier(s: Session, policy_id: str, row_protocol_id: str | None, site_protocol_id: str,
                evaluated_protocols: set[str]) -> str:
    """The tier of a published policy (see :func:`tier_of`).

    Verified if the store holds a verified result for it, or the zoo's evaluations hold a row
    under the site's protocol.
    """
    hit = s.scalars(select(VerifiedResult.id).where(VerifiedResult.policy_id == policy_id,
                                                    VerifiedResult.tier == Tier.VERIFIED)).first()
    return tier_of(row_protocol_id, hit is not None or site_protocol_id in evaluated_protocols)
