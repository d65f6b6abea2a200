"""Rendering pages: the Jinja2 environment (autoescaped) and :func:`html`, for every route module.

Route modules import :func:`html` from here, never from :mod:`jumpstart_site.app`: the app
assembles the routers, the routers never import the app (no import circle).

Numbers on pages are rounded for people (:func:`human`, :func:`fixed`); the ``/api`` twins of
the pages keep exact values.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import jinja2
from fastapi import Request
from fastapi.responses import HTMLResponse
from fastapi.templating import Jinja2Templates

__all__ = ["templates_env", "html", "human", "fixed", "SIGNIFICANT"]

_HERE = Path(__file__).resolve().parent
#: Significant digits of a number shown on a page (its exact value stays in the JSON).
SIGNIFICANT = 3


def fixed(value: Any, decimals: int = 3) -> str:
    """A score with a fixed number of decimals (``—`` for None or a non-finite value)."""
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return "—" if value is None else str(value)
    if not math.isfinite(value):
        return "—"
    return f"{value:.{decimals}f}"


def human(value: Any, digits: int = SIGNIFICANT) -> str:
    """Any value for a page: floats to ``digits`` significant digits, the rest as text.

    Integers (and booleans) are shown whole; a float keeps at least ``digits`` significant
    digits and never more decimals than it needs (``0.000312``, ``12.3``, ``1235``); None is
    ``—``. Scientific notation only below 1e-6 or from 1e15 up.
    """
    if value is None:
        return "—"
    if isinstance(value, bool) or isinstance(value, int):
        return str(value)
    if not isinstance(value, float):
        return str(value)
    if not math.isfinite(value):
        return "—"
    if value == 0:
        return "0"
    magnitude = abs(value)
    if magnitude < 1e-6 or magnitude >= 1e15:
        return f"{value:.{digits - 1}e}"
    decimals = max(0, digits - 1 - math.floor(math.log10(magnitude)))
    text = f"{value:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def templates_env() -> jinja2.Environment:
    """The pages' Jinja2 environment: templates from the package, autoescaping always on.

    Filters: ``num`` (:func:`fixed`, scores), ``human`` (:func:`human`, any value), ``zip``.
    """
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(_HERE / "templates")),
                             autoescape=True, undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True)
    env.filters["num"] = fixed
    env.filters["human"] = human
    env.filters["zip"] = lambda a, b: list(zip(a or [], b or [], strict=False))
    return env


def html(request: Request, template: str, context: dict[str, Any]) -> HTMLResponse:
    """Render a page template with ``context`` (autoescaped), with the app's environment."""
    templates: Jinja2Templates = request.app.state.templates
    return templates.TemplateResponse(request, template, context)
