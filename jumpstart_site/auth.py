"""API tokens, per-token rate limits and the forms' CSRF check.

Tokens are ``jz_`` + 43 URL-safe characters from :func:`secrets.token_urlsafe` (256 bits). Only
their sha256 is stored; a presented token is hashed, looked up by that hash and the stored hash
compared with :func:`hmac.compare_digest` (the lookup by hash reveals nothing about a token that
has not been guessed already). A revoked token is refused like an unknown one.

Rate limit: a token may make ``rate_per_hour`` submissions in any 60-minute window, counted from
the submissions table (so it holds across the site's processes).

CSRF (forms only; the JSON API takes a bearer token, which a browser never sends by itself): the
form page sets a random ``jz_csrf`` cookie (``SameSite=Strict``, ``HttpOnly``) and puts the same
value in a hidden field; a POST must carry both, equal (double-submit), and an ``Origin`` header,
when the browser sends one, of this site.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass

from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session

from .errors import Forbidden, InvalidQuery, RateLimited, Unauthorized
from .store.models import Submission, Token

__all__ = ["TokenInfo", "create_token", "revoke_token", "authenticate", "check_rate", "bearer",
           "require_maintainer",
           "CSRF_COOKIE", "new_csrf", "check_csrf"]

_TOKEN_RE = re.compile(r"^jz_[A-Za-z0-9_-]{43}$")
CSRF_COOKIE = "jz_csrf"
_WINDOW = dt.timedelta(hours=1)


@dataclass(frozen=True)
class TokenInfo:
    """An authenticated token: its row id, name, role and hourly submission limit."""

    id: int
    name: str
    is_maintainer: bool
    rate_per_hour: int


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode("ascii")).hexdigest()


def create_token(engine: Engine, name: str, *, maintainer: bool = False, rate_per_hour: int = 20) -> str:
    """Create a token and return it (the only time it is seen: only its hash is stored).

    Raises:
        InvalidQuery: an empty or over-long name, or a rate outside 1..10000.
    """
    name = name.strip()
    if not 1 <= len(name) <= 100 or not name.isprintable():
        raise InvalidQuery("name", name, "1 to 100 printable characters")
    if isinstance(rate_per_hour, bool) or not 1 <= rate_per_hour <= 10_000:
        raise InvalidQuery("rate_per_hour", rate_per_hour, "an integer in 1..10000")
    token = "jz_" + secrets.token_urlsafe(32)
    with Session(engine) as s, s.begin():
        s.add(Token(name=name, token_sha256=_digest(token), is_maintainer=maintainer,
                    rate_per_hour=rate_per_hour))
    return token


def revoke_token(engine: Engine, token: str) -> bool:
    """Revoke a token; False when it is unknown or already revoked."""
    with Session(engine) as s, s.begin():
        done = s.execute(update(Token).where(Token.token_sha256 == _digest(token),
                                             Token.revoked_at.is_(None))
                         .values(revoked_at=dt.datetime.now(dt.UTC)))
        return bool(done.rowcount)


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header (None when absent)."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise Unauthorized("the Authorization header must be 'Bearer <token>'")
    return value.strip()


def authenticate(engine: Engine, token: str | None) -> TokenInfo:
    """The token's row, or :class:`Unauthorized` (no token, malformed, unknown or revoked)."""
    if not token:
        raise Unauthorized("an API token is required: send 'Authorization: Bearer <token>' "
                           "(a maintainer creates one with 'jumpstart-zoo token create')")
    if not _TOKEN_RE.match(token):
        raise Unauthorized("not a token of this site (expected 'jz_' and 43 URL-safe characters)")
    digest = _digest(token)
    with Session(engine) as s:
        row = s.scalars(select(Token).where(Token.token_sha256 == digest)).first()
        if row is None or not hmac.compare_digest(row.token_sha256, digest) or row.revoked_at is not None:
            raise Unauthorized("unknown or revoked token")
        return TokenInfo(row.id, row.name, bool(row.is_maintainer), int(row.rate_per_hour))


def check_rate(session: Session, token: TokenInfo, now: dt.datetime | None = None) -> None:
    """Refuse a submission over the token's hourly limit.

    Raises:
        RateLimited: ``rate_per_hour`` submissions in the last 60 minutes already.
    """
    now = now or dt.datetime.now(dt.UTC)
    since = now - _WINDOW
    recent = session.execute(select(func.count(), func.min(Submission.created_at))
                             .where(Submission.token_id == token.id,
                                    Submission.created_at > since)).one()
    if recent[0] >= token.rate_per_hour:
        oldest = recent[1] if recent[1] is not None else now
        if oldest.tzinfo is None:
            oldest = oldest.replace(tzinfo=dt.UTC)
        raise RateLimited(token.rate_per_hour, max(1, int((oldest + _WINDOW - now).total_seconds())))


def require_maintainer(token: TokenInfo) -> None:
    """Refuse a non-maintainer token on a maintainer-only route."""
    if not token.is_maintainer:
        raise Forbidden("this route is for maintainers' tokens only")


def new_csrf() -> str:
    """A fresh CSRF value for a form's cookie and hidden field."""
    return secrets.token_urlsafe(32)


def check_csrf(cookie: str | None, field: str | None, origin: str | None, host: str | None) -> None:
    """Double-submit check of a form POST.

    Raises:
        Forbidden: the cookie or field is missing, they differ, or ``Origin`` is another site.
    """
    if not cookie or not field or not hmac.compare_digest(cookie.encode(), field.encode()):
        raise Forbidden("the form's CSRF check failed: reload the form and submit it again")
    if origin and origin != "null" and host:
        if origin.split("://", 1)[-1].rstrip("/") != host:
            raise Forbidden(f"a form posted from another origin ({origin[:80]!r}) is refused")

