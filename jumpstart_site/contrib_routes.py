"""Contributing: submit a policy (API and form), follow its job, flag or re-run a result.

- ``POST /api/submissions`` — ``Authorization: Bearer <token>``; a multipart body of separate
  parts (:data:`~jumpstart_site.submissions.service.PARTS`), streamed with caps; 201 with the
  submission and job ids (200 with ``duplicate: true`` for parts already submitted).
- ``GET /api/submissions[?state=]``, ``GET /api/submissions/{id}``: state, reason, claims, results.
- ``POST /api/claimed-scores`` — a per-dataset scores table (the analysis module's CSV format:
  ``dataset,algorithm,score`` + optional ``collection, expert_source, ci95_halfwidth``; any
  algorithm name, since it is for an algorithm the zoo may not have): stored as tier ``claimed``,
  never mixed into verified results (a policy of an algorithm outside the zoo's ten cannot be
  submitted for verification yet).
- ``POST /api/results/{id}/flag``, ``POST /api/submissions/{id}/rerun`` — maintainers only.
- Pages: ``/submit`` (the form; CSRF double-submit), ``/submissions``, ``/submissions/{id}``
  (refreshes itself while the job is PENDING or RUNNING), ``/results`` (every stored result by
  tier, flagged ones with the reason).
"""

from __future__ import annotations

import io
import math
from typing import Annotated, Any

from fastapi import APIRouter, Header, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from sqlalchemy import select

from jumpstart_zoo import catalog

from . import auth, contrib_views
from .app import html
from .errors import InvalidQuery, InvalidSubmission, NotFound
from .state import Site
from .store.models import Flag, Submission, Tier, VerifiedResult
from .submissions.multipart import read_multipart
from .submissions.service import accept, part_specs

__all__ = ["api", "pages"]

api = APIRouter(prefix="/api", tags=["contribute"])
pages = APIRouter(include_in_schema=False)

_SCORES_MAX_BYTES = 1 * 2**20
_SCORES_MAX_ROWS = 20_000
_SCORES_COLUMNS = {"dataset", "algorithm", "score", "collection", "expert_source", "ci95_halfwidth"}


def _site(request: Request) -> Site:
    return request.app.state.site


async def _receive(request: Request, form: bool) -> Any:
    site = _site(request)
    specs = part_specs(site.model_max_bytes, form=form)
    return await read_multipart(request.headers.get("content-type", ""),
                                request.headers.get("content-length"), request.stream(), specs,
                                site.data_dir / "tmp", max_total=site.model_max_bytes + 4 * 2**20)


def _accept(site: Site, upload: Any, token: auth.TokenInfo) -> Any:
    try:
        return accept(site.sessions, site.blobs, upload, token, site.protocol.id)
    finally:
        upload.cleanup()


# ---------------------------------------------------------------- JSON API
@api.post("/submissions", status_code=201, summary="Submit a policy (multipart: model.safetensors, "
          "config.json, provenance.json, optional claimed.json and title)")
async def api_submit(request: Request, authorization: Annotated[str | None, Header()] = None) -> Response:
    """Validate and store a submission, and queue its evaluation under the site's protocol."""
    from starlette.concurrency import run_in_threadpool

    site = _site(request)
    token = auth.authenticate(site.engine, auth.bearer(authorization))
    upload = await _receive(request, form=False)
    done = await run_in_threadpool(_accept, site, upload, token)
    body = {"submission_id": done.submission_id, "job_id": done.job_id, "duplicate": done.duplicate,
            "algorithm": done.algorithm, "dataset": done.dataset, "protocol_id": site.protocol.id,
            "url": f"/submissions/{done.submission_id}", "api": f"/api/submissions/{done.submission_id}"}
    return JSONResponse(body, status_code=200 if done.duplicate else 201)


@api.get("/submissions", summary="The newest submissions and their jobs' states")
def api_submissions(request: Request, state: str | None = None, limit: int = 100) -> dict[str, Any]:
    """Newest first."""
    with _site(request).sessions() as s:
        return {"submissions": contrib_views.submissions(s, state, limit)}


@api.get("/submissions/{submission_id}", summary="One submission: state, reason, claims, results")
def api_submission(request: Request, submission_id: int) -> dict[str, Any]:
    """Its jobs (state and reason) and results (tier, flags)."""
    with _site(request).sessions() as s:
        return contrib_views.submission(s, submission_id)


@api.get("/results", summary="Every stored result by tier: verified, imported, claimed")
def api_results(request: Request, dataset: str | None = None, tier: str | None = None) -> dict[str, Any]:
    """Best first; flagged results stay listed with their flags."""
    with _site(request).sessions() as s:
        return {"results": contrib_views.results(s, dataset, tier)}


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
          "(CSV dataset,algorithm,score): shown as tier 'claimed'")
async def api_claimed_scores(request: Request,
                             authorization: Annotated[str | None, Header()] = None) -> Response:
    """Store each row as a ``claimed`` result (never mixed into verified leaderboards)."""
    from .submissions.multipart import PartSpec

    site = _site(request)
    token = auth.authenticate(site.engine, auth.bearer(authorization))
    specs = {"scores.csv": PartSpec(_SCORES_MAX_BYTES, is_file=False)}
    upload = await read_multipart(request.headers.get("content-type", ""),
                                  request.headers.get("content-length"), request.stream(), specs,
                                  site.data_dir / "tmp", max_total=_SCORES_MAX_BYTES + 64 * 1024)
    rows = _scores_rows(upload.parts["scores.csv"].read())
    with site.sessions() as s, s.begin():
        for r in rows:
            s.add(VerifiedResult(algorithm=r["algorithm"], dataset=r["dataset"], tier=Tier.CLAIMED,
                                 protocol_id=f"claimed-by-token-{token.id}", normalized_score=r["score"]))
    return JSONResponse({"stored": len(rows), "tier": "claimed"}, status_code=201)


@api.post("/results/{result_id}/flag",
          summary="Flag a result (maintainers): it stays visible with the reason")
def api_flag(request: Request, result_id: int, body: dict[str, Any],
             authorization: Annotated[str | None, Header()] = None) -> dict[str, Any]:
    """``{"reason": "..."}``."""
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
          "evaluation under the site's protocol (maintainers)")
def api_rerun(request: Request, submission_id: int,
              authorization: Annotated[str | None, Header()] = None) -> dict[str, Any]:
    """Queue a new job; the earlier results stay."""
    from .queue import rerun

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
    upload = await _receive(request, form=True)
    try:
        auth.check_csrf(request.cookies.get(auth.CSRF_COOKIE), upload.text("csrf"),
                        request.headers.get("origin"), request.headers.get("host"))
        token = auth.authenticate(site.engine, upload.text("token").strip())
    except BaseException:
        upload.cleanup()
        raise
    done = await run_in_threadpool(_accept, site, upload, token)
    return RedirectResponse(f"/submissions/{done.submission_id}", status_code=303)


@pages.get("/submissions", response_class=HTMLResponse)
def submissions_page(request: Request, state: str | None = None) -> HTMLResponse:
    """Every submission, newest first, with state, claimed and verified scores and tier."""
    state = state or None
    with _site(request).sessions() as s:
        rows = contrib_views.submissions(s, state)
    return html(request, "submissions.html", {"rows": rows, "state": state,
                                              "states": contrib_views.STATES})


@pages.get("/submissions/{submission_id}", response_class=HTMLResponse)
def submission_page(request: Request, submission_id: int) -> HTMLResponse:
    """A submission: state and reason, claimed beside measured, its published policy."""
    with _site(request).sessions() as s:
        data = contrib_views.submission(s, submission_id)
    return html(request, "submission.html", {"data": data, "protocol": _site(request).protocol})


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

