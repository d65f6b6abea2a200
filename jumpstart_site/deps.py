"""What every route module shares, apart from the app: the site of a request, whether it is a HEAD.

Route modules import these (and :func:`jumpstart_site.templating.html`), never
:mod:`jumpstart_site.app`, which only assembles the routers, middleware and error handlers.
"""

from __future__ import annotations

from fastapi import Request

from .state import Site

__all__ = ["HEAD_SCOPE_KEY", "is_head", "site_of"]

#: Set in the scope of a HEAD request that :class:`jumpstart_site.app.HeadAsGet` routes as GET.
HEAD_SCOPE_KEY = "jumpstart_site.head"


def is_head(request: Request) -> bool:
    """Whether the request is a HEAD routed as GET (send the headers; the body is dropped)."""
    return bool(request.scope.get(HEAD_SCOPE_KEY))


def site_of(request: Request) -> Site:
    """The app's :class:`~jumpstart_site.state.Site`."""
    return request.app.state.site
