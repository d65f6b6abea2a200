"""The JumpStart Zoo site: a FastAPI + Jinja2 app over a zoo, the harness and the analysis library.

``create_app(zoo=..., db_url=...)`` builds it; ``jumpstart-zoo serve`` runs it. It imports
:mod:`jumpstart_zoo` and :mod:`eval_harness`; neither imports it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fastapi import FastAPI

__all__ = ["create_app"]


def create_app(*args: Any, **kwargs: Any) -> FastAPI:
    """Build the app (see :func:`jumpstart_site.app.create_app`); FastAPI is imported on call."""
    from .app import create_app as _create

    return _create(*args, **kwargs)
