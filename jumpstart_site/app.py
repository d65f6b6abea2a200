"""The FastAPI application: pages (Jinja2, autoescaped), the same data under ``/api``, errors.

``create_app(zoo=..., db_url=...)`` opens the zoo and the store (migrating it to the latest
schema) and returns the app; ``/docs`` serves the OpenAPI documentation. Typed errors map to
HTTP statuses through :data:`STATUS`: a page gets an HTML error page, ``/api`` a JSON body
``{"error": {"type", "message"}}`` — one message that names the valid choices.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import jinja2
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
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

from .errors import (
    Forbidden,
    InvalidQuery,
    InvalidSubmission,
    NotFound,
    RateLimited,
    Unauthorized,
    UploadTooLarge,
)
from .state import Site

__all__ = ["create_app", "STATUS", "SECURITY_HEADERS", "templates_env", "html"]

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


def templates_env() -> jinja2.Environment:
    """The pages' Jinja2 environment: templates from the package, autoescaping always on."""
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(_HERE / "templates")),
                             autoescape=True, undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True)
    env.filters["num"] = lambda v, d=3: "—" if v is None else f"{v:.{d}f}"
    env.filters["zip"] = lambda a, b: list(zip(a or [], b or [], strict=False))
    return env


def _warm(site: Site) -> None:
    """Precompute what the home page needs; a failure here shows again on the page that needs it."""
    try:
        site.warm()
    except Exception:  # the request that needs the data raises it properly
        logging.getLogger(__name__).warning("warm-up of the site's caches failed", exc_info=True)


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
    from .analysis_routes import router as analysis_router
    from .contrib_routes import api as contrib_api
    from .contrib_routes import pages as contrib_pages
    from .routes import api_router, page_router

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        threading.Thread(target=_warm, args=(app.state.site,), name="jumpstart-site-warm",
                         daemon=True).start()
        yield
        app.state.site.close()

    app = FastAPI(title="JumpStart Zoo", description="Strong, audited offline-RL baselines: "
                  "leaderboards, datasets, policies and search over one zoo.",
                  docs_url=None, redoc_url=None, lifespan=lifespan)  # /docs: our own page, no CDN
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
        return _error_response(request, status, type(exc).__name__, message)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> Response:
        return _error_response(request, 422, "InvalidQuery", _one_line(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        message = "no such page" if exc.status_code == 404 else str(exc.detail)
        return _error_response(request, exc.status_code, "HTTPError", message)

    return app


def html(request: Request, template: str, context: dict[str, Any]) -> HTMLResponse:
    """Render a page template with ``context`` (autoescaped)."""
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(request, template, context)
