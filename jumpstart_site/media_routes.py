"""Rollout videos a policy page plays, served with byte ranges (browsers seek MP4 with them).

- ``/policies/<algorithm>/<dataset>/<selector>/preview.mp4``: the artifact's optional preview,
  read through :meth:`jumpstart_zoo.Registry.preview` — the verified read the weights get (the
  manifest's size and sha256, the canonical folder, no link).
- ``/policies/<algorithm>/<dataset>/<selector>/videos/episode-<k>.mp4``: a rollout that
  ``jumpstart-eval run ID --video <zoo>/videos/ID`` recorded into the zoo; not in the manifest,
  so checked by :func:`jumpstart_site.zoo_files.read_video` (inside the zoo, no link, a regular
  file under a size bound, an MP4 ``ftyp`` box, the folder's ``video.json`` naming the policy
  and any sha256 it lists).

Both answer ``Range: bytes=a-b`` (one range; ``a-`` and ``-n`` too) with 206 and
``Content-Range``, an unsatisfiable range with 416, and send ``Accept-Ranges``, an ``ETag`` (the
bytes' sha256) and ``X-Content-SHA256``; anything else, or an ``If-Range`` that is not the
ETag, gets the whole file (200).
"""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, Header, Request
from fastapi.responses import JSONResponse, Response

from jumpstart_zoo.hashing import sha256_bytes

from . import params
from .errors import NotFound
from .state import Site
from .zoo_files import read_video

__all__ = ["router", "ranged"]

router = APIRouter(include_in_schema=False)
_RANGE = re.compile(r"bytes=(\d{0,18})-(\d{0,18})")


def _site(request: Request) -> Site:
    return request.app.state.site


def ranged(data: bytes, sha256: str, range_header: str | None, if_range: str | None,
           filename: str) -> Response:
    """``data`` as ``video/mp4``, whole (200) or the one byte range asked for (206, or 416).

    Args:
        data: the verified bytes.
        sha256: their sha256 (hex): the ETag.
        range_header: the request's ``Range`` (None: whole).
        if_range: the request's ``If-Range``: a range is honoured only if it is this ETag.
        filename: the name in ``Content-Disposition: inline``.
    """
    etag = f'"{sha256}"'
    headers = {"Accept-Ranges": "bytes", "ETag": etag, "X-Content-SHA256": sha256,
               "Content-Disposition": f'inline; filename="{filename}"', "Cache-Control": "no-cache"}
    size = len(data)
    m = _RANGE.fullmatch((range_header or "").strip())
    if m is None or (m[1] == "" and m[2] == "") or (if_range is not None and if_range.strip() != etag):
        return Response(data, media_type="video/mp4", headers=headers)
    if m[1] == "":  # the last n bytes
        start, end = max(0, size - int(m[2])), size - 1
    else:
        start = int(m[1])
        end = min(size - 1, int(m[2])) if m[2] != "" else size - 1
    if start >= size or end < start:
        return JSONResponse({"error": {"type": "RangeNotSatisfiable",
                                       "message": f"range {range_header[:60]!r} is outside the file's "
                                                  f"{size} bytes"}},
                            status_code=416, headers={**headers, "Content-Range": f"bytes */{size}"})
    return Response(data[start:end + 1], status_code=206, media_type="video/mp4",
                    headers={**headers, "Content-Range": f"bytes {start}-{end}/{size}"})


RangeH = Annotated[str | None, Header(alias="range")]
IfRangeH = Annotated[str | None, Header(alias="if-range")]


@router.get("/policies/{algorithm}/{dataset}/{selector}/preview.mp4")
def preview(request: Request, algorithm: str, dataset: str, selector: str,
            range_: RangeH = None, if_range: IfRangeH = None) -> Response:
    """The artifact's rollout preview, verified against the manifest before a byte is sent."""
    pid = params.policy_id(algorithm, dataset, selector)
    data = _site(request).registry.preview(pid)
    if data is None:
        raise NotFound("preview", str(pid), reason="this policy was published without preview.mp4")
    return ranged(data, sha256_bytes(data), range_, if_range, "preview.mp4")


@router.get("/policies/{algorithm}/{dataset}/{selector}/videos/{name}")
def rollout_video(request: Request, algorithm: str, dataset: str, selector: str, name: str,
                  range_: RangeH = None, if_range: IfRangeH = None) -> Response:
    """A rollout the zoo recorded for this policy (``videos/<id>/episode-<k>.mp4``), checked."""
    pid = params.policy_id(algorithm, dataset, selector)
    site = _site(request)
    policy_id = site.registry.resolve(pid)["policy_id"]
    data, sha = read_video(site, pid, policy_id, name)
    return ranged(data, sha, range_, if_range, name)
