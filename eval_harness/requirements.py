"""Recorded vs installed library versions: what differs, and whether it is known to matter.

Two records are compared with what is installed here:

- the dataset's Minari metadata ``requirements`` (``"gymnasium-robotics>=1.2.3"``, ...), a
  specifier each: a mismatch is an installed version outside it (or a package not installed);
- the protocol's ``library_versions`` (``jumpstart-study``: the study's ``uv.lock``), an exact
  version each.

Each mismatch is ``{"package", "recorded", "installed", "source", "finding"}``: ``finding`` is
the entry of ``manifests/protocols/notes/version_differences.json`` for the dataset's env family,
the package and these two versions (whether dynamics or rewards differ, with sources), or
``"not checked"``. :func:`warn_mismatches` logs one line per distinct set, once per process.
"""

from __future__ import annotations

import json
import logging
from functools import lru_cache
from typing import Any

from packaging.requirements import InvalidRequirement, Requirement
from packaging.version import InvalidVersion, Version

from jumpstart_zoo.versions import package_version

from .protocol import protocols_dir

__all__ = ["requirement_mismatches", "version_differences", "warn_mismatches", "warn_once",
           "LOGGER"]

#: The harness's logger: its warnings are single lines on stderr (Python's last-resort handler
#: when the application configures none).
LOGGER = logging.getLogger("eval_harness")
_WARNED: set[str] = set()


def warn_once(key: str, message: str) -> None:
    """Log ``message`` as one warning line, the first time ``key`` is seen in this process."""
    if key in _WARNED:
        return
    _WARNED.add(key)
    LOGGER.warning(" ".join(message.split()))


@lru_cache(maxsize=1)
def version_differences() -> tuple[dict[str, Any], ...]:
    """The entries of ``manifests/protocols/notes/version_differences.json`` (empty if absent).

    Each: ``family``, ``package``, ``versions`` (two version strings, unordered),
    ``dynamics``/``rewards`` (``"same"``, ``"differs"`` or ``"unknown"``), ``detail``,
    ``sources``.
    """
    path = protocols_dir() / "notes" / "version_differences.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return ()
    entries = doc.get("entries") if isinstance(doc, dict) else None
    return tuple(e for e in entries or [] if isinstance(e, dict))


def _same_version(a: str, b: str) -> bool:
    try:
        return Version(a) == Version(b)
    except InvalidVersion:
        return a == b


def _finding(family: str, package: str, recorded: str, installed: str | None) -> str:
    """What is known about dynamics/rewards of ``family`` between the two versions."""
    if installed is None:
        return "not installed"
    for e in version_differences():
        versions = e.get("versions") or []
        if (e.get("family") == family and e.get("package") == package and len(versions) == 2
                and any(_same_version(recorded, v) for v in versions)
                and any(_same_version(installed, v) for v in versions)):
            return (f"{family}: dynamics {e.get('dynamics', 'unknown')}, rewards "
                    f"{e.get('rewards', 'unknown')} ({e.get('detail', '')})")
    return "not checked"


def _name(package: str) -> str:
    return package.strip().lower().replace("_", "-")


def requirement_mismatches(requirements: list[str] | None, library_versions: dict[str, str],
                           family: str) -> list[dict[str, Any]]:
    """Recorded versions that the installed ones do not meet.

    Args:
        requirements: the dataset's Minari ``requirements`` (PEP 508 strings; None: none).
        library_versions: the protocol's ``{package: exact version}``.
        family: the dataset's env family (catalog ``domain``), to look up findings.

    Returns:
        ``[{"package", "recorded", "installed", "source", "finding"}]``, dataset requirements
        first; ``installed`` is None when the package is missing; ``recorded`` is the
        requirement text (dataset) or the version (protocol).
    """
    out: list[dict[str, Any]] = []
    for text in requirements or []:
        try:
            req = Requirement(text)
        except InvalidRequirement:
            out.append({"package": text[:80], "recorded": text[:80], "installed": None,
                        "source": "dataset requirements", "finding": "unparseable requirement"})
            continue
        installed = package_version(req.name)
        ok = installed is not None and (not req.specifier
                                        or req.specifier.contains(installed, prereleases=True))
        if not ok:
            pinned = [s.version for s in req.specifier if s.operator in ("==", "===")]
            out.append({"package": _name(req.name), "recorded": str(req.specifier) or text,
                        "installed": installed, "source": "dataset requirements",
                        "finding": _finding(family, _name(req.name), pinned[0], installed)
                        if pinned else ("not installed" if installed is None else "not checked")})
    for package, version in sorted(library_versions.items()):
        installed = package_version(package)
        if installed is None or not _same_version(installed, version):
            out.append({"package": package, "recorded": version, "installed": installed,
                        "source": "protocol library_versions",
                        "finding": _finding(family, package, version, installed)})
    return out


def warn_mismatches(mismatches: list[dict[str, Any]], family: str, what: str) -> None:
    """One warning line for a set of mismatches (once per process per distinct set)."""
    if not mismatches:
        return
    parts = [f"{m['package']} {m['installed'] or 'missing'} (recorded {m['recorded']}; "
             f"{m['source']})" for m in mismatches]
    findings = sorted({m["finding"].split(" (")[0] for m in mismatches})
    key = json.dumps([family, parts], sort_keys=True)
    warn_once(key, f"eval_harness: {what}: installed " + ", ".join(parts) + "; known effect: "
              + "; ".join(findings) + " — recorded in the result's requirement_mismatches")
