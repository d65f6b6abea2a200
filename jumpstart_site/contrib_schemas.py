"""Response and request models of the contribution routes (:mod:`jumpstart_site.contrib_routes`).

The store's rows allow more fields than declared (the contribution code may grow them); the
upload bodies are described here as OpenAPI request bodies, since the routes stream them.
"""

from __future__ import annotations

from typing import Any

from pydantic import ConfigDict, Field

from .schemas import Open, Page, Result, Strict, Timestamp

__all__ = ["SubmitBody", "SubmissionsPage", "SubmissionBody", "ResultsPage", "ClaimedBody", "FlagBody",
           "FlagRequest", "RerunBody", "MULTIPART_SUBMISSION", "MULTIPART_SCORES"]


class SubmitBody(Open):
    """A stored submission and its queued job (``duplicate``: these parts were submitted before)."""

    submission_id: int
    job_id: int | None
    duplicate: bool
    algorithm: str
    dataset: str
    protocol_id: str
    url: str
    api: str


class SubmissionLine(Open):
    """A submission with its latest job's state."""

    id: int
    title: str | None
    algorithm: str
    dataset: str
    state: str
    reason: str | None
    claimed_score: Any = None
    verified_score: float | None
    policy_id: str | None
    tier: str
    created_at: Timestamp | None


class SubmissionsPage(Page):
    """One page of submissions, newest first."""

    model_config = ConfigDict(extra="allow")
    submissions: list[SubmissionLine]


class Job(Open):
    """An evaluation job of a submission."""

    id: int
    state: str
    reason: str | None
    protocol_id: str
    created_at: Timestamp | None


class SubmissionBody(Open):
    """A submission: its parts' hashes, claims, jobs and results."""

    id: int
    algorithm: str
    dataset: str
    created_at: Timestamp | None
    state: str | None
    jobs: list[Job]
    results: list[Result]
    tier: str
    policy_id: str | None
    verified_score: float | None


class ResultsPage(Page):
    """One page of the store's results, ranked by tier, then score."""

    model_config = ConfigDict(extra="allow")
    results: list[Result]


class ClaimedBody(Strict):
    """What a claimed-scores table stored: rows new (``stored``) and already claimed (``duplicates``)."""

    stored: int
    duplicates: int
    tier: str
    ids: list[int] = Field(description="every row's result id, existing or new, in the table's order")


class FlagRequest(Strict):
    """A maintainer's flag."""

    reason: str = Field(min_length=1, max_length=2000)


class FlagBody(Open):
    """The stored flag."""

    flag_id: int
    result_id: int
    reason: str


class RerunBody(Open):
    """The re-run's job."""

    job_id: int
    submission_id: int


def _part(description: str, binary: bool = True) -> dict[str, Any]:
    return {"type": "string", **({"format": "binary"} if binary else {}), "description": description}


#: The multipart body of ``POST /api/submissions`` (separate parts; never an archive or a pickle).
MULTIPART_SUBMISSION: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": {"type": "object", "required": ["model.safetensors", "config.json",
                                                                       "provenance.json"],
                                       "properties": {
        "model.safetensors": _part("the weights (safetensors; at most the site's model cap, 256 MiB "
                                   "by default)"),
        "config.json": _part("the artifact config (JSON, at most 1 MiB)"),
        "provenance.json": _part("the provenance (JSON, at most 1 MiB)"),
        "claimed.json": _part("optional: what the submitter claims, e.g. {\"normalized_score\": 0.7}"),
        "title": _part("optional: a title", binary=False)}}}}}}
#: The multipart body of ``POST /api/claimed-scores``.
MULTIPART_SCORES: dict[str, Any] = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": {"type": "object", "required": ["scores.csv"], "properties": {
        "scores.csv": _part("CSV dataset,algorithm,score (+ optional collection, expert_source, "
                            "ci95_halfwidth); at most 1 MiB and 20,000 rows")}}}}}}
