"""Contributing: submit a policy (API and form), follow its job, flag or re-run a result.

- ``POST /api/submissions`` — ``Authorization: Bearer <token>``; a multipart body of separate
  parts (:data:`~jumpstart_site.submissions.service.PARTS`), streamed with caps; 201 with the
  submission and job ids (200 with ``duplicate: true`` for parts already submitted).
- ``GET /api/submissions[?state=&page=&per_page=]``, ``GET /api/submissions/{id}``: state, reason,
  claims, results; ``GET /api/results[?dataset=&tier=&page=&per_page=]`` (the site's paging).
- ``POST /api/claimed-scores`` — a per-dataset scores table (the analysis module's CSV format:
  ``dataset,algorithm,score`` + optional ``collection, expert_source, ci95_halfwidth``; any
  algorithm name, since it is for an algorithm the zoo may not have): stored as tier ``claimed``,
  never mixed into verified results (a policy of an algorithm outside the zoo's ten cannot be
  submitted for verification yet). A row the same token claimed already (same dataset,
  algorithm and score) is not stored again: the answer lists its existing id; a table with at
  least one new row counts against the token's hourly limit (201), one with none does not (200).
  Listings rank every claimed score below the verified and imported ones.
- ``POST /api/results/{id}/flag``, ``POST /api/submissions/{id}/rerun`` — maintainers only.
- Pages: ``/submit`` (the form; CSRF double-submit), ``/submissions``, ``/submissions/{id}``
  (refreshes itself while the job is PENDING or RUNNING), ``/results`` (every stored result by
  tier, flagged ones with the reason).

Every upload route authenticates before it reads the body: the API from ``Authorization``, the
form from its ``csrf`` and ``token`` fields, which come before its file parts (the reader calls
the check when the first file part begins; a token sent after the files is refused). A token
over its hourly limit is refused then too (429 with ``Retry-After``), and again, atomically, in
the transaction that would store (:func:`~jumpstart_site.auth.hold_quota`). Path ids are
bounded to 1..2**63-1 (404 otherwise).
"""

from __future__ import annotations

import io
import math
from typing import Annotated, Any

from fastapi import APIRouter, Header, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from sqlalchemy import select

from jumpstart_zoo import catalog

from . import auth, contrib_schemas, contrib_views, params, schemas
from .errors import InvalidQuery, InvalidSubmission, NotFound, Unauthorized
from .paging import PageQ, PerPageQ, page_body
from .state import Site
from .store.models import ClaimUpload, Flag, Submission, Tier, VerifiedResult
from .submissions.multipart import read_multipart
from .submissions.service import accept, part_specs
from .templating import html
from .worker import health

__all__ = ["api", "pages"]

api = APIRouter(prefix="/api", tags=["contribute"])
pages = APIRouter(include_in_schema=False)

_SCORES_MAX_BYTES = 1 * 2**20
_SCORES_MAX_ROWS = 20_000
_SCORES_COLUMNS = {"dataset", "algorithm", "score", "collection", "expert_source", "ci95_halfwidth"}


def _site(request: Request) -> Site:
    return request.app.state.site


def _precheck(site: Site, token: auth.TokenInfo) -> None:
    """Refuse a token over its hourly limit before its body is read (hold_quota decides later)."""
    with site.sessions() as s:
        auth.check_rate(s, token)


async def _receive(request: Request, form: bool, before_files: Any = None) -> Any:
    site = _site(request)
    specs = part_specs(site.model_max_bytes, form=form)
    upload = await read_multipart(request.headers.get("content-type", ""),
                                  request.headers.get("content-length"), request.stream(), specs,
                                  site.data_dir / "tmp", max_total=site.model_max_bytes + 4 * 2**20,
                                  before_files=before_files)
    request.state.body_read = True  # an error from here on need not close the connection
    return upload


def _accept(site: Site, upload: Any, token: auth.TokenInfo) -> Any:
    try:
        return accept(site.sessions, site.blobs, upload, token, site.protocol.id)
    finally:
        upload.cleanup()


# ---------------------------------------------------------------- JSON API
@api.post("/submissions", status_code=201, summary="Submit a policy (multipart: model.safetensors, "
          "config.json, provenance.json, optional claimed.json and title)",
          response_model=contrib_schemas.SubmitBody, openapi_extra=contrib_schemas.MULTIPART_SUBMISSION,
          responses={200: {"model": contrib_schemas.SubmitBody, "description": "These parts were submitted "
                           "before: the first submission (duplicate: true)"},
                     **schemas.errors(401, 413, 422, 429, 500)})
async def api_submit(request: Request, authorization: Annotated[str | None, Header()] = None) -> Response:
    """Validate and store a submission, and queue its evaluation under the site's protocol."""
    from starlette.concurrency import run_in_threadpool

    site = _site(request)
    token = auth.authenticate(site.engine, auth.bearer(authorization))  # before a byte of the body
    _precheck(site, token)
    upload = await _receive(request, form=False)
    done = await run_in_threadpool(_accept, site, upload, token)
    body = {"submission_id": done.submission_id, "job_id": done.job_id, "duplicate": done.duplicate,
            "algorithm": done.algorithm, "dataset": done.dataset, "protocol_id": site.protocol.id,
            "url": f"/submissions/{done.submission_id}", "api": f"/api/submissions/{done.submission_id}"}
    return JSONResponse(body, status_code=200 if done.duplicate else 201)


@api.get("/submissions", summary="The newest submissions and their jobs' states (paged)",
         response_model=contrib_schemas.SubmissionsPage, responses=schemas.errors(422, 500))
def api_submissions(request: Request, state: str | None = None, page: PageQ = 1,
                    per_page: PerPageQ = 50) -> dict[str, Any]:
    """Newest first."""
    with _site(request).sessions() as s:
        rows = contrib_views.submissions(s, state, per_page, offset=(page - 1) * per_page)
        return page_body("submissions", rows, contrib_views.count_submissions(s, state), page, per_page)


@api.get("/submissions/{submission_id}", summary="One submission: state, reason, claims, results",
         response_model=contrib_schemas.SubmissionBody, responses=schemas.errors(404, 422, 500))
def api_submission(request: Request, submission_id: int) -> dict[str, Any]:
    """Its jobs (state and reason) and results (tier, flags)."""
    submission_id = params.row_id("submission", submission_id)
    with _site(request).sessions() as s:
        return contrib_views.submission(s, submission_id)


@api.get("/results", summary="Every stored result by tier: verified, imported, claimed (paged)",
         response_model=contrib_schemas.ResultsPage, responses=schemas.errors(422, 500))
def api_results(request: Request, dataset: str | None = None, tier: str | None = None,
                page: PageQ = 1, per_page: PerPageQ = 50) -> dict[str, Any]:
    """Verified first, then imported, then claimed, best first in each; flagged ones with their flags."""
    with _site(request).sessions() as s:
        rows = contrib_views.results(s, dataset, tier, limit=per_page, offset=(page - 1) * per_page)
        return page_body("results", rows, contrib_views.count_results(s, dataset, tier), page, per_page)


def _scores_rows(data: bytes) -> list[dict[str, Any]]:
    import pandas as pd

    try:
        frame = pd.read_csv(io.BytesIO(data), dtype={"dataset": str, "algorithm": str},
                            nrows=_SCORES_MAX_ROWS + 1)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InvalidSubmission("scores.csv", f"not a CSV table ({str(exc)[:120]})") from None
    cols = [str(c) for c in frame.columns]
    if not {"dataset", "algorithm", "score"} <= set(cols) or not set(cols) <= _SCORES_COLUMNS:
        raise InvalidSubmission("scores.csv", f"columns must be dataset, algorithm, score (+ optional "
                                              f"collection, expert_source, ci95_halfwidth: the analysis "
                                              f"module's scores format); got {','.join(cols)[:120]}")
    if len(frame) > _SCORES_MAX_ROWS or frame.empty:
        raise InvalidSubmission("scores.csv", f"1 to {_SCORES_MAX_ROWS} rows")
    rows = []
    for i, r in enumerate(frame.itertuples(index=False)):
        try:
            entry = catalog.get(str(r.dataset))
        except Exception:  # noqa: BLE001 - DatasetNotFound names the choices
            raise InvalidSubmission("scores.csv",
                                    f"row {i + 1}: unknown dataset {str(r.dataset)[:60]!r}") from None
        algo = str(r.algorithm)
        if not (1 <= len(algo) <= 32 and algo.replace("-", "").replace("_", "").isalnum()):
            raise InvalidSubmission("scores.csv",
                                    f"row {i + 1}: algorithm must be 1-32 letters, digits, - or _")
        score = float(r.score) if isinstance(r.score, (int, float)) else math.nan
        if not math.isfinite(score) or abs(score) > 1e6:
            raise InvalidSubmission("scores.csv", f"row {i + 1}: score must be a finite number")
        rows.append({"dataset": entry.dataset, "algorithm": algo, "score": score})
    keys = [(r["dataset"], r["algorithm"]) for r in rows]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise InvalidSubmission("scores.csv", f"({dup[0]}, {dup[1]}) appears twice: one score per "
                                              "dataset and algorithm")
    return rows


@api.post("/claimed-scores", status_code=201, summary="Claim per-dataset scores for a new algorithm "
          "(CSV dataset,algorithm,score): shown as tier 'claimed'",
          response_model=contrib_schemas.ClaimedBody, openapi_extra=contrib_schemas.MULTIPART_SCORES,
          responses={200: {"model": contrib_schemas.ClaimedBody, "description": "Every row was claimed "
                           "before: nothing stored"}, **schemas.errors(401, 413, 422, 429, 500)})
async def api_claimed_scores(request: Request,
                             authorization: Annotated[str | None, Header()] = None) -> Response:
    """Store each new row as a ``claimed`` result (never mixed into verified leaderboards).

    A row this token claimed before (same dataset, algorithm and score) is not stored again;
    ``ids`` lists every row's result id, existing or new, in the table's order. 201 when at
    least one row was new (one use of the token's hourly limit), 200 when none was.
    """
    from starlette.concurrency import run_in_threadpool

    from .submissions.multipart import PartSpec

    site = _site(request)
    token = auth.authenticate(site.engine, auth.bearer(authorization))  # before a byte of the body
    _precheck(site, token)
    specs = {"scores.csv": PartSpec(_SCORES_MAX_BYTES, is_file=False)}
    upload = await read_multipart(request.headers.get("content-type", ""),
                                  request.headers.get("content-length"), request.stream(), specs,
                                  site.data_dir / "tmp", max_total=_SCORES_MAX_BYTES + 64 * 1024)
    request.state.body_read = True
    part = upload.parts["scores.csv"]
    rows = _scores_rows(part.read())
    ids, stored = await run_in_threadpool(_store_claims, site, token, rows, part.sha256)
    return JSONResponse({"stored": stored, "duplicates": len(rows) - stored, "tier": "claimed",
                         "ids": ids}, status_code=201 if stored else 200)


def _store_claims(site: Site, token: auth.TokenInfo, rows: list[dict[str, Any]],
                  sha256: str) -> tuple[list[int], int]:
    """Insert the rows this token has not claimed yet; ``(every row's id, how many were new)``.

    One transaction, started by :func:`~jumpstart_site.auth.hold_quota`: the token's row is
    locked, so two identical tables posted at once store their rows once, and the hourly count
    and the insert are one step. When every row exists already it rolls back (nothing counted).
    """
    protocol = f"claimed-by-token-{token.id}"
    have: dict[tuple[str, str, float], int] = {}
    try:
        with site.sessions() as s, s.begin():
            now = auth.hold_quota(s, token)
            for r in s.scalars(select(VerifiedResult).where(
                    VerifiedResult.tier == Tier.CLAIMED, VerifiedResult.protocol_id == protocol,
                    VerifiedResult.dataset.in_({r["dataset"] for r in rows}),
                    VerifiedResult.algorithm.in_({r["algorithm"] for r in rows}))):
                have.setdefault((r.dataset, r.algorithm, r.normalized_score), r.id)
            new = [VerifiedResult(algorithm=r["algorithm"], dataset=r["dataset"], tier=Tier.CLAIMED,
                                  protocol_id=protocol, normalized_score=r["score"], created_at=now)
                   for r in rows if (r["dataset"], r["algorithm"], r["score"]) not in have]
            if not new:  # nothing to store: roll back, so this table does not use the token's limit
                raise _NothingNew
            s.add_all(new)
            s.add(ClaimUpload(token_id=token.id, rows=len(new), sha256=sha256, created_at=now))
            s.flush()
            for row in new:
                have[(row.dataset, row.algorithm, row.normalized_score)] = row.id
    except _NothingNew:
        new = []
    return [have[(r["dataset"], r["algorithm"], r["score"])] for r in rows], len(new)


class _NothingNew(Exception):
    """Every row of a claimed-scores table is stored already (rolls the transaction back)."""


@api.post("/results/{result_id}/flag",
          summary="Flag a result (maintainers): it stays visible with the reason",
          response_model=contrib_schemas.FlagBody, responses=schemas.errors(401, 403, 404, 422, 500),
          openapi_extra={"requestBody": {"content": {"application/json": {
              "schema": contrib_schemas.FlagRequest.model_json_schema()}}}})
def api_flag(request: Request, result_id: int, body: dict[str, Any],
             authorization: Annotated[str | None, Header()] = None) -> dict[str, Any]:
    """``{"reason": "..."}``."""
    result_id = params.row_id("result", result_id)
    site = _site(request)
    token = auth.authenticate(site.engine, auth.bearer(authorization))
    auth.require_maintainer(token)
    reason = body.get("reason") if isinstance(body, dict) else None
    if not isinstance(reason, str) or not 1 <= len(reason.strip()) <= 2000:
        raise InvalidQuery("reason", str(reason)[:60], "1 to 2000 characters")
    with site.sessions() as s, s.begin():
        if s.get(VerifiedResult, result_id) is None:
            raise NotFound("result", str(result_id))
        flag = Flag(result_id=result_id, token_id=token.id, reason=reason.strip())
        s.add(flag)
        s.flush()
        return {"flag_id": flag.id, "result_id": result_id, "reason": flag.reason}


@api.post("/submissions/{submission_id}/rerun", status_code=201, summary="Re-run a submission's "
          "evaluation under the site's protocol (maintainers)",
          response_model=contrib_schemas.RerunBody, responses=schemas.errors(401, 403, 404, 422, 500))
def api_rerun(request: Request, submission_id: int,
              authorization: Annotated[str | None, Header()] = None) -> dict[str, Any]:
    """Queue a new job; the earlier results stay."""
    from .queue import rerun

    submission_id = params.row_id("submission", submission_id)
    site = _site(request)
    token = auth.authenticate(site.engine, auth.bearer(authorization))
    auth.require_maintainer(token)
    with site.sessions() as s:
        if s.get(Submission, submission_id) is None:
            raise NotFound("submission", str(submission_id))
    return {"job_id": rerun(site.engine, submission_id, site.protocol.id), "submission_id": submission_id}


# ---------------------------------------------------------------- pages
@pages.get("/favicon.ico")
def favicon() -> Response:
    """Browsers ask for /favicon.ico whatever the page links: send them to the SVG icon."""
    return RedirectResponse("/static/favicon.svg", status_code=308)


@pages.get("/submit", response_class=HTMLResponse)
def submit_page(request: Request) -> HTMLResponse:
    """The submission form (sets the CSRF cookie)."""
    csrf = auth.new_csrf()
    page = html(request, "submit.html", {"csrf": csrf, "protocol": _site(request).protocol,
                                         "max_mb": _site(request).model_max_bytes // 2**20})
    page.set_cookie(auth.CSRF_COOKIE, csrf, httponly=True, samesite="strict", path="/submit")
    return page


@pages.post("/submit")
async def submit_form(request: Request) -> Response:
    """The form's POST: CSRF, token, the same validation as the API; then to the submission's page."""
    from starlette.concurrency import run_in_threadpool

    site = _site(request)
    if not request.cookies.get(auth.CSRF_COOKIE):  # refuse before reading the body
        auth.check_csrf(None, None, None, None)
    held: list[auth.TokenInfo] = []

    def before_files(upload: Any) -> None:
        """The form's csrf and token fields precede its files: check them before any file byte."""
        auth.check_csrf(request.cookies.get(auth.CSRF_COOKIE), upload.text("csrf"),
                        request.headers.get("origin"), request.headers.get("host"))
        if "token" not in upload.parts:
            raise Unauthorized("an API token is required, in the form's token field before its "
                                    "files (a browser sends the fields in the form's order)")
        token = auth.authenticate(site.engine, upload.text("token").strip())
        _precheck(site, token)
        held.append(token)

    upload = await _receive(request, form=True, before_files=before_files)
    done = await run_in_threadpool(_accept, site, upload, held[0])
    return RedirectResponse(f"/submissions/{done.submission_id}", status_code=303)


@pages.get("/submissions", response_class=HTMLResponse)
def submissions_page(request: Request, state: str | None = None) -> HTMLResponse:
    """Every submission, newest first, with state, claimed and verified scores and tier."""
    state = state or None
    with _site(request).sessions() as s:
        rows = contrib_views.submissions(s, state)
        workers = health.status(s)
    return html(request, "submissions.html", {"rows": rows, "state": state, "workers": workers,
                                              "states": contrib_views.STATES})


@pages.get("/submissions/{submission_id}", response_class=HTMLResponse)
def submission_page(request: Request, submission_id: int) -> HTMLResponse:
    """A submission: state and reason, claimed beside measured, its published policy."""
    submission_id = params.row_id("submission", submission_id)
    with _site(request).sessions() as s:
        data = contrib_views.submission(s, submission_id)
        workers = health.status(s)
    return html(request, "submission.html", {"data": data, "protocol": _site(request).protocol,
                                             "workers": workers})


@pages.get("/results", response_class=HTMLResponse)
def results_page(request: Request, dataset: str | None = None, tier: str | None = None) -> HTMLResponse:
    """The results leaderboard by tier."""
    dataset, tier = dataset or None, tier or None
    if dataset is not None:
        dataset = catalog.get(dataset).dataset
    with _site(request).sessions() as s:
        rows = contrib_views.results(s, dataset, tier)
        datasets = sorted(set(s.scalars(select(VerifiedResult.dataset).distinct())))
    return html(request, "results.html", {"rows": rows, "dataset": dataset, "tier": tier,
                                          "tiers": [t.value for t in Tier], "datasets": datasets})

