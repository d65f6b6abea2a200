"""Where a zoo policy's score comes from (its tier), and protocols named as people know them.

Tiers of a published policy, first match wins:

- ``verified`` — *verified by this site*: this site's workers measured it under the site's
  protocol (a ``verified`` result in the store, or a row of the zoo's evaluations under the
  site's protocol).
- ``imported`` — *imported from the study's release*: the manifest's score is the release's.
- ``measured-at-publish`` — *measured by the harness at publish*: its provenance holds the
  evaluation harness's own document (a protocol whose fields hash to the recorded protocol id,
  per-episode returns and seeds), as ``train``/``sweep``/``retrain-p95`` write it. Its log is
  linked when the zoo's evaluations hold a run of the same protocol with identical per-episode
  returns and an MCAP log.
- ``claimed`` — *claimed*: a score (or none) recorded where it was trained, not re-measured.
"""

from __future__ import annotations

import functools
import json
from typing import Any

from sqlalchemy import select

from .state import Site

__all__ = ["TIER_LABELS", "protocol_name", "harness_protocol", "policy_tier"]

#: Tier → what the page says it means.
TIER_LABELS = {
    "verified": "verified by this site",
    "imported": "imported from the study's release",
    "measured-at-publish": "measured by the harness at publish",
    "claimed": "claimed",
}
_MAX_NAME = 80
_MAX_PROTOCOL_TEXT = 1 << 20


@functools.lru_cache(maxsize=1)
def _known() -> dict[str, str]:
    """``{protocol id: name}`` of the protocols shipped under ``manifests/protocols/``."""
    from eval_harness.protocol import list_protocols

    out = {p.id: (p.name or name) for name, p in list_protocols().items()}
    from jumpstart_zoo.importer.release import RELEASE_PROTOCOL_ID

    out.setdefault(RELEASE_PROTOCOL_ID, "the study's release")
    return out


def _name_of(doc: Any) -> str | None:
    if isinstance(doc, str) and len(doc) <= _MAX_PROTOCOL_TEXT:
        try:
            doc = json.loads(doc)
        except ValueError:
            return None
    name = doc.get("name") if isinstance(doc, dict) else None
    if isinstance(name, str) and 0 < len(name) <= _MAX_NAME and name.isprintable():
        return name
    return None


def protocol_name(protocol_id: str | None, doc: Any = None) -> str | None:
    """A protocol's name: the one its recorded document gives, else a shipped protocol's.

    Args:
        protocol_id: the id (``p-<12 hex>``).
        doc: the protocol document recorded with the score (a dict, or its JSON text), if any.

    Returns:
        The name (printable, at most 80 characters), or None when nothing names it.
    """
    if protocol_id is None:
        return None
    return _name_of(doc) or _known().get(protocol_id)


def harness_protocol(evaluation: Any) -> Any:
    """The :class:`~eval_harness.protocol.Protocol` of a provenance evaluation that the harness wrote.

    The document must hold the protocol whose fields hash to its ``protocol_id``, and as many
    per-episode returns as seeds (at least one); anything else is None (not the harness's).
    """
    from eval_harness.errors import ProtocolError
    from eval_harness.protocol import Protocol

    if not isinstance(evaluation, dict) or not isinstance(evaluation.get("protocol"), dict):
        return None
    returns, seeds = evaluation.get("returns"), evaluation.get("seeds")
    if not (isinstance(returns, list) and isinstance(seeds, list) and returns and len(returns) == len(seeds)):
        return None
    try:
        proto = Protocol.from_dict(evaluation["protocol"], "provenance evaluation")
    except (ProtocolError, TypeError, ValueError):
        return None
    return proto if proto.id == evaluation.get("protocol_id") else None


def _verified_by_site(site: Site, policy_id: str, evaluated: set[str]) -> bool:
    from .store.models import Tier, VerifiedResult

    if site.protocol.id in evaluated:
        return True
    with site.sessions() as s:
        hit = s.scalars(select(VerifiedResult.id).where(VerifiedResult.policy_id == policy_id,
                                                        VerifiedResult.tier == Tier.VERIFIED)).first()
    return hit is not None


def policy_tier(site: Site, row: dict[str, Any], provenance: dict[str, Any] | None,
                evaluations: list[dict[str, Any]]) -> dict[str, Any]:
    """The tier of a published policy and what backs it.

    Args:
        site: the site (its protocol, its store).
        row: the policy's manifest row.
        provenance: its verified provenance (None when it failed verification).
        evaluations: its rows of the zoo's evaluations, each with ``mcap`` as the page shows it
            (:func:`jumpstart_site.zoo_files.mcap_log`).

    Returns:
        ``{"tier", "label", "protocol_id", "protocol_name", "log"}``; ``log`` is the evaluation
        log backing a ``verified`` or ``measured-at-publish`` tier (``mcap`` form), or None.
    """
    from jumpstart_zoo.importer.release import RELEASE_PROTOCOL_ID

    by_protocol = {e["protocol_id"]: e for e in evaluations}
    if _verified_by_site(site, row["policy_id"], set(by_protocol)):
        tier, pid, name = "verified", site.protocol.id, site.protocol.name or protocol_name(site.protocol.id)
        log = (by_protocol.get(pid) or {}).get("mcap")
    elif row.get("protocol_id") == RELEASE_PROTOCOL_ID:
        tier, pid, name, log = "imported", RELEASE_PROTOCOL_ID, protocol_name(RELEASE_PROTOCOL_ID), None
    else:
        ev = (provenance or {}).get("evaluation")
        proto = harness_protocol(ev)
        if proto is not None:
            tier, pid = "measured-at-publish", proto.id
            name = proto.name or protocol_name(proto.id)
            same = by_protocol.get(pid) or {}
            log = same.get("mcap") if list(same.get("returns") or []) == list(ev["returns"]) else None
        else:
            tier, pid = "claimed", row.get("protocol_id")
            name, log = protocol_name(pid, (ev or {}).get("protocol") if isinstance(ev, dict) else None), None
    return {"tier": tier, "label": TIER_LABELS[tier], "protocol_id": pid, "protocol_name": name, "log": log}
