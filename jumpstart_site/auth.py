"""API tokens, per-token rate limits and the forms' CSRF check.

Tokens are ``jz_`` + 43 URL-safe characters from :func:`secrets.token_urlsafe` (256 bits). Only
their sha256 is stored; a presented token is hashed, looked up by that hash and the stored hash
compared with :func:`hmac.compare_digest` (the lookup by hash reveals nothing about a token that
has not been guessed already). A revoked token is refused like an unknown one.

Rate limit: a token may store ``rate_per_hour`` things — policy submissions and claimed-scores
tables together — in any 60-minute window, counted from the ``submissions`` and
``claim_uploads`` tables (so it holds across the site's processes). :func:`hold_quota` makes the
count and the caller's insert one atomic step: it is the first statement of the inserting
transaction, a conditional ``UPDATE tokens ... RETURNING`` of the token's row, which locks that
row on PostgreSQL and takes the database's one write lock on SQLite (WAL), so concurrent requests
of one token count one after the other and see each other's inserts. :func:`check_rate` is the
same count without the lock, run before a request's body is read (an over-limit request is
refused before it uploads anything); only :func:`hold_quota` is authoritative.

CSRF (forms only; the JSON API takes a bearer token, which a browser never sends by itself): the
form page sets a random ``jz_csrf`` cookie (``SameSite=Strict``, ``HttpOnly``) and puts the same
value in a hidden field; a POST must carry both, equal (double-submit), and an ``Origin`` header,
when the browser sends one, of this site.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import math
import re
import secrets
from dataclasses import dataclass

from sqlalchemy import Engine, select, update
from sqlalchemy.orm import Session

from .errors import Forbidden, InvalidQuery, RateLimited, Unauthorized
from .store.models import ClaimUpload, Submission, Token

__all__ = ["TokenInfo", "create_token", "revoke_token", "authenticate", "check_rate", "hold_quota",
           "bearer", "require_maintainer", "WWW_AUTHENTICATE",
           "CSRF_COOKIE", "new_csrf", "check_csrf"]

_TOKEN_RE = re.compile(r"^jz_[A-Za-z0-9_-]{43}$")
CSRF_COOKIE = "jz_csrf"
#: The challenge every 401 carries (RFC 6750).
WWW_AUTHENTICATE = 'Bearer realm="jumpstart-zoo"'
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


def _uses_since(session: Session, token_id: int, since: dt.datetime) -> list[dt.datetime]:
    """When the token stored something (submissions and claimed-scores tables) after ``since``."""
    times = [*session.scalars(select(Submission.created_at).where(Submission.token_id == token_id,
                                                                   Submission.created_at > since)),
             *session.scalars(select(ClaimUpload.created_at).where(ClaimUpload.token_id == token_id,
                                                                    ClaimUpload.created_at > since))]
    return sorted(t if t.tzinfo is not None else t.replace(tzinfo=dt.UTC) for t in times)


def _refuse_over(session: Session, token_id: int, limit: int, now: dt.datetime) -> None:
    uses = _uses_since(session, token_id, now - _WINDOW)
    if len(uses) >= limit:
        # the window frees a use when the (n - limit + 1)-th oldest one leaves it
        frees = uses[len(uses) - limit] + _WINDOW
        wait = math.ceil((frees - now).total_seconds())  # clocks of several machines may differ:
        raise RateLimited(limit, min(max(1, wait), int(_WINDOW.total_seconds())))  # 1 s .. 1 h


def check_rate(session: Session, token: TokenInfo, now: dt.datetime | None = None) -> None:
    """Refuse a token that has used its hourly limit already (a pre-check: no lock is taken).

    Raises:
        RateLimited: ``rate_per_hour`` uses in the last 60 minutes already; ``retry_after_s`` is
            when the window frees one.
    """
    _refuse_over(session, token.id, token.rate_per_hour, now or dt.datetime.now(dt.UTC))


def hold_quota(session: Session, token: TokenInfo, now: dt.datetime | None = None) -> dt.datetime:
    """Take one use of the token's hourly limit inside the caller's transaction, or refuse.

    Must be the first statement of the transaction that then inserts the submission or the
    claimed-scores upload: it writes the token's row (``UPDATE ... WHERE id = :id AND
    revoked_at IS NULL RETURNING rate_per_hour``), which holds that row's lock on PostgreSQL and
    SQLite's write lock until the caller commits or rolls back. A refusal raises, so the
    caller's transaction rolls back with nothing stored.

    Returns:
        The time of this use, taken once the lock is held (default): the caller stores it as
        the inserted row's ``created_at``, so uses are counted in the order they were granted.

    Raises:
        Unauthorized: the token was revoked since it was authenticated.
        RateLimited: the limit is used up (with the seconds until the window frees a use).
    """
    row = session.execute(update(Token).where(Token.id == token.id, Token.revoked_at.is_(None))
                          .values(last_used_at=now or dt.datetime.now(dt.UTC))
                          .returning(Token.rate_per_hour)
                          .execution_options(synchronize_session=False)).first()
    if row is None:
        raise Unauthorized("unknown or revoked token")
    now = now or dt.datetime.now(dt.UTC)  # after the wait for the lock
    _refuse_over(session, token.id, int(row[0]), now)
    return now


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

