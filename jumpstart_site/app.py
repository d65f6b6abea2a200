"""The FastAPI application: pages (Jinja2, autoescaped), the same data under ``/api``, errors.

``create_app(zoo=..., db_url=...)`` opens the zoo and the store (migrating it to the latest
schema) and returns the app; ``/docs`` serves the OpenAPI documentation. Typed errors map to
HTTP statuses through :data:`STATUS`: a page gets an HTML error page, ``/api`` a JSON body
``{"error": {"type", "message"}}`` — one message that names the valid choices. Every 401 carries
``WWW-Authenticate: Bearer realm="jumpstart-zoo"``, every 429 ``Retry-After`` (seconds until the
token's hourly window frees a use), and a refusal sent before an upload's body was read
``Connection: close`` (the server stops receiving the rest). ``HEAD`` answers wherever ``GET``
does, with GET's status and headers and no body (:class:`HeadAsGet`). Every route depends on
:func:`~jumpstart_site.params.reject_unknown_query` (an unknown query parameter is a 422).

This module only assembles: routers, middleware, error handlers. The route modules import
:mod:`jumpstart_site.templating` and :mod:`jumpstart_site.deps`, never this module.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.exceptions import HTTPException as StarletteHTTPException

from jumpstart_zoo.errors import (
    ArtifactError,
    DatasetNotFound,
    IntegrityError,
    InvalidPolicyId,
    JumpStartZooError,
    ManifestError,
    PolicyNotFound,
)

from .analysis_routes import router as analysis_router
from .auth import WWW_AUTHENTICATE
from .contrib_routes import api as contrib_api
from .contrib_routes import pages as contrib_pages
from .deps import HEAD_SCOPE_KEY, is_head
from .errors import (
    Forbidden,
    InvalidQuery,
    InvalidSubmission,
    NotFound,
    RateLimited,
    Unauthorized,
    UploadTooLarge,
)
from .media_routes import router as media_router
from .pages import page_router
from .params import reject_unknown_query
from .routes import api_router
from .state import Site
from .templating import html, templates_env
from .workers_routes import router as workers_router

__all__ = ["create_app", "STATUS", "SECURITY_HEADERS", "HEAD_SCOPE_KEY", "HeadAsGet", "is_head",
           "templates_env", "html"]

_HERE = Path(__file__).resolve().parent
_MAX_MESSAGE = 600  # characters of an error message (a URL can be long)

#: Exception type → HTTP status, first match wins.
STATUS: list[tuple[type[BaseException], int]] = [
    (InvalidQuery, 422),
    (InvalidSubmission, 422),
    (UploadTooLarge, 413),
    (Unauthorized, 401),
    (Forbidden, 403),
    (RateLimited, 429),
    (InvalidPolicyId, 404),
    (PolicyNotFound, 404),
    (DatasetNotFound, 404),
    (NotFound, 404),
    (IntegrityError, 500),   # a file changed on disk: refused, never served
    (ArtifactError, 500),
    (ManifestError, 500),
    (JumpStartZooError, 500),
]


#: Sent with every response (a handler may set a stricter Content-Security-Policy): nothing is
#: loaded from another origin and no inline script runs.
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self'; style-src 'self'; "
                               "frame-ancestors 'none'; form-action 'self'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
    "X-Frame-Options": "DENY",
}


def _warm(site: Site) -> None:
    """Precompute what the home page needs; a failure here shows again on the page that needs it."""
    try:
        site.warm()
    except Exception:  # the request that needs the data raises it properly
        logging.getLogger(__name__).warning("warm-up of the site's caches failed", exc_info=True)


class HeadAsGet:
    """ASGI middleware: a ``HEAD`` request is routed as ``GET``; the response's body is dropped.

    The status and every header (``Content-Length`` included) are GET's; a route that can answer
    a HEAD more cheaply than by building the body (a download) checks :func:`is_head`. A route
    without GET answers HEAD with GET's 405.
    """

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        """Route a HEAD as GET and drop the body; pass everything else through."""
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return
        # a copy: the server keeps its own scope (it must still know the request was a HEAD)
        inner = {**scope, "method": "GET", HEAD_SCOPE_KEY: True}

        async def send_headers_only(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.body":
                if message.get("more_body", False):
                    return
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        await self.app(inner, receive, send_headers_only)


def _is_api(request: Request) -> bool:
    return request.url.path.startswith("/api/")


def _error_response(request: Request, status: int, kind: str, message: str) -> Response:
    if _is_api(request) or request.url.path.startswith("/plots/"):
        return JSONResponse({"error": {"type": kind, "message": message}}, status_code=status)
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(request, "error.html",
                                      {"status": status, "kind": kind, "message": message},
                                      status_code=status)


def _one_line(errors: list[dict[str, Any]]) -> str:
    e = errors[0]
    where = ".".join(str(p) for p in e.get("loc", ())[1:]) or "request"
    return f"invalid {where}: {e.get('msg', 'bad value')}"


def create_app(zoo: str | Path | None = None, db_url: str | None = None, *,
               site: Site | None = None, bootstrap_reps: int | None = None,
               data_dir: str | Path | None = None, protocol: Any = None,
               model_max_bytes: int | None = None) -> FastAPI:
    """The site over ``zoo`` with its store at ``db_url`` (migrated on start).

    Args:
        zoo: a zoo folder, ``hf://org/name`` or None (``$JUMPSTART_ZOO_HOME/zoo``).
        db_url: a SQLAlchemy URL (None: ``sqlite:///$JUMPSTART_ZOO_HOME/site.db``).
        site: an already opened :class:`~jumpstart_site.state.Site` (then the rest is unused).
        bootstrap_reps: replicates of the pages' confidence intervals (default 1000).
        data_dir: the site's data folder (submitted blobs, job folders).
        protocol: the official protocol submissions are verified under (name, file or Protocol).
        model_max_bytes: cap of a submitted ``model.safetensors`` (see :class:`~jumpstart_site.state.Site`).
    """
    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        warm = threading.Thread(target=_warm, args=(app.state.site,), name="jumpstart-site-warm",
                                daemon=True)
        warm.start()
        yield
        warm.join(timeout=60)  # not torn down mid-computation (native code in a dying thread aborts)
        app.state.site.close()

    app = FastAPI(title="JumpStart Zoo", description="Strong, audited offline-RL baselines: "
                  "leaderboards, datasets, policies and search over one zoo.",
                  docs_url=None, redoc_url=None, lifespan=lifespan,  # /docs: our own page, no CDN
                  dependencies=[Depends(reject_unknown_query)])  # ?unknown=1 is a 422 everywhere
    if site is None:
        extra = {} if bootstrap_reps is None else {"bootstrap_reps": bootstrap_reps}
        site = Site(zoo, db_url, data_dir=data_dir, protocol=protocol, model_max_bytes=model_max_bytes,
                    **extra)
    app.state.site = site
    app.state.templates = Jinja2Templates(env=templates_env())
    app.mount("/static", StaticFiles(directory=str(_HERE / "static")), name="static")
    app.include_router(api_router)
    app.include_router(analysis_router)
    app.include_router(contrib_api)
    app.include_router(contrib_pages)
    app.include_router(media_router)
    app.include_router(workers_router)
    app.include_router(page_router)

    @app.middleware("http")
    async def _headers(request: Request, call_next: Any) -> Response:
        response = await call_next(request)
        for key, value in SECURITY_HEADERS.items():
            response.headers.setdefault(key, value)
        return response

    @app.exception_handler(JumpStartZooError)
    async def _typed(request: Request, exc: JumpStartZooError) -> Response:
        status = next(code for kind, code in STATUS if isinstance(exc, kind))
        message = " ".join(str(exc).split()).replace(request.app.state.site.zoo_url, "this zoo")
        if len(message) > _MAX_MESSAGE:
            message = message[:_MAX_MESSAGE] + "…"
        if status == 500:  # say what failed, not where the server keeps its files
            message = f"{type(exc).__name__}: the zoo's data failed a check; the file was not served"
        response = _error_response(request, status, type(exc).__name__, message)
        if status == 401:
            response.headers["WWW-Authenticate"] = WWW_AUTHENTICATE
        if isinstance(exc, RateLimited):
            response.headers["Retry-After"] = str(exc.retry_after_s)
        if _body_unread(request):
            response.headers["Connection"] = "close"
        return response

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> Response:
        return _error_response(request, 422, "InvalidQuery", _one_line(list(exc.errors())))

    app.add_middleware(HeadAsGet)  # outermost: every layer inside sees a GET

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        message = "no such page" if exc.status_code == 404 else str(exc.detail)
        return _error_response(request, exc.status_code, "HTTPError", message)

    return app


def _body_unread(request: Request) -> bool:
    """Whether the request has a body its route did not read (refused before it).

    The upload routes mark a body they read whole: ``request.state.body_read``.
    """
    has_body = request.headers.get("content-length", "0") not in ("", "0") or \
        "transfer-encoding" in request.headers
    return has_body and not getattr(request.state, "body_read", False)
