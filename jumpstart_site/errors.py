"""The site's typed errors, beside the library's hierarchy (:mod:`jumpstart_zoo.errors`).

Every class subclasses :class:`jumpstart_zoo.errors.JumpStartZooError` and a standard-library
type. The app maps them to HTTP statuses in one table (:data:`jumpstart_site.app.STATUS`).
"""

from __future__ import annotations

from collections.abc import Sequence

from jumpstart_zoo.errors import JumpStartZooError, close_matches

__all__ = ["SiteError", "InvalidQuery", "NotFound", "StoreError", "InvalidSubmission", "UploadTooLarge",
           "Unauthorized", "Forbidden", "RateLimited", "JobError"]


class SiteError(JumpStartZooError):
    """Base class of every error the site raises deliberately."""


class InvalidQuery(SiteError, ValueError):
    """A query parameter is malformed or not one of its valid values (HTTP 422).

    Attributes:
        param: the parameter's name.
        value: the value given.
        choices: the valid values, when there is a finite set.
    """

    def __init__(self, param: str, value: object, reason: str = "", choices: Sequence[str] = ()):
        self.param = param
        self.value = value
        self.choices = list(choices)
        msg = f"invalid {param} {str(value)[:100]!r}"
        if reason:
            msg += f": {reason}"
        if self.choices:
            same = [c for c in self.choices if c.lower() == str(value).lower()]
            near = same or close_matches(str(value), self.choices)
            if near:
                msg += "; did you mean " + " or ".join(f"'{c}'" for c in near) + "?"
            shown = self.choices if len(self.choices) <= 20 else [*self.choices[:20], "..."]
            msg += "; valid: " + ", ".join(shown)
        super().__init__(msg)


class NotFound(SiteError, LookupError):
    """A URL names nothing this site serves (HTTP 404).

    Attributes:
        what: what was looked up (``"file"``, ``"dataset"``, ...).
        value: the name given.
        choices: the valid names, when there is a finite set.
    """

    def __init__(self, what: str, value: str, choices: Sequence[str] = (), reason: str = ""):
        self.what = what
        self.value = value
        self.choices = list(choices)
        msg = f"no {what} {str(value)[:100]!r}"
        if reason:
            msg += f" ({reason})"
        if self.choices:
            msg += "; valid: " + ", ".join(self.choices)
        super().__init__(msg)

    def __str__(self) -> str:  # LookupError would otherwise repr() the message
        return str(self.args[0])


class StoreError(SiteError, RuntimeError):
    """The site's database cannot be opened or migrated.

    Attributes:
        url: the database URL, password removed.
    """

    def __init__(self, url: str, reason: str):
        self.url = url
        super().__init__(f"site database {url}: {reason}")


class InvalidSubmission(SiteError, ValueError):
    """A submitted part failed validation before anything was stored (HTTP 422).

    Attributes:
        part: the part (``model.safetensors``, ``config.json``, a form field, ...).
        reason: what is wrong, naming the valid choices where there is a finite set.
    """

    def __init__(self, part: str, reason: str, choices: Sequence[str] = ()):
        self.part = part
        self.reason = reason
        self.choices = list(choices)
        msg = f"submission part {str(part)[:100]!r}: {reason}"
        if self.choices:
            msg += "; valid: " + ", ".join(self.choices)
        super().__init__(msg)


class UploadTooLarge(SiteError, ValueError):
    """An upload (or one of its parts) is over its size cap, counted while streaming (HTTP 413).

    Attributes:
        part: the part, or ``"request"`` for the whole body.
        limit: the cap in bytes.
    """

    def __init__(self, part: str, limit: int):
        self.part = part
        self.limit = limit
        super().__init__(f"upload part {str(part)[:100]!r} is larger than its limit of {limit} bytes")


class Unauthorized(SiteError, PermissionError):
    """No API token, or a token that is unknown or revoked (HTTP 401)."""


class Forbidden(SiteError, PermissionError):
    """The token may not do this (maintainer-only route), or a form's CSRF check failed (HTTP 403)."""


class RateLimited(SiteError, RuntimeError):
    """The token has used its submissions for this hour (HTTP 429, with ``Retry-After``).

    Attributes:
        limit: uses allowed per hour (policy submissions and claimed-scores tables together).
        retry_after_s: seconds until the 60-minute window frees a use (1 to 3600).
    """

    def __init__(self, limit: int, retry_after_s: int):
        self.limit = limit
        self.retry_after_s = retry_after_s
        super().__init__(f"rate limit: {limit} submissions per hour for this token (policies and "
                         f"claimed-scores tables together); retry in {retry_after_s} s")


class JobError(SiteError, RuntimeError):
    """An evaluation job cannot be run, or its result is malformed (the job is marked FAILED)."""
