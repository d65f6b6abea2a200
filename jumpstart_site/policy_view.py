"""The data of a policy page (and of ``/api/policies/...``): one JSON-able dict.

Everything shown is read through the registry's verified reads: every file of the policy is
read back and checked (:meth:`jumpstart_zoo.Registry.info`'s per-file status, or
:func:`jumpstart_site.downloads.check_files` when the config or provenance itself fails), so a
file its download would refuse is flagged (``integrity.ok`` false, the page shows a warning)
instead of the page rendering as if nothing were wrong; config, provenance and card are shown
only when verified.
Paths are zoo-relative (an MCAP log outside the zoo by its file name only); values are exact
(pages round them).
"""

from __future__ import annotations

import json
import math
from typing import Any
from urllib.parse import quote, urlencode

import pyarrow.compute as pc

from jumpstart_zoo.errors import ArtifactError, IntegrityError
from jumpstart_zoo.ids import PolicyId, parse_policy_id

from .downloads import FILE_PROBLEMS, check_files
from .intervals import episode_ci
from .state import Site
from .tiers import policy_tier, protocol_name
from .urls import algorithm_url, dataset_url, policy_url
from .zoo_files import mcap_log, policy_videos

__all__ = ["policy", "POLICY_FIELDS", "load_snippet", "iso"]

#: Manifest fields shown on a policy page (the rest stays in the JSON's ``row``).
POLICY_FIELDS = ["algorithm", "dataset", "minari_id", "collection", "expert_source", "action_space",
                 "selector", "trial", "seed", "aliases", "backend", "search", "study", "gradient_steps",
                 "epochs", "wall_time_s", "normalized_score", "return_mean", "return_std",
                 "n_episodes", "protocol_id", "dataset_sha256", "code_commit", "created_at"]
_EVALUATION_FIELDS = ["policy_id", "protocol_id", "protocol", "normalized_score", "return_mean",
                      "return_std", "n_episodes", "returns", "lengths", "seeds", "r_random", "r_expert",
                      "env_id", "model_sha256", "steps_per_s", "created_at"]


def iso(v: Any) -> Any:
    """A timestamp as ISO 8601 with its time zone (naive ones are UTC); other values as they are."""
    import datetime as dt

    if isinstance(v, dt.datetime):
        return (v if v.tzinfo is not None else v.replace(tzinfo=dt.UTC)).isoformat()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def load_snippet(policy_id: str) -> str:
    """The two lines that pull a policy with the library."""
    return f'import jumpstart_zoo as jz\npolicy = jz.load("{policy_id}")'


def _evaluations(site: Site, policy_id: str, url: str) -> list[dict[str, Any]]:
    evals = site.evaluations()
    out = []
    for e in evals.filter(pc.equal(evals.column("policy_id"), policy_id)).to_pylist():
        q = urlencode({"protocol": e["protocol_id"]})
        out.append({**{k: iso(e.get(k)) for k in _EVALUATION_FIELDS},
                    "protocol_name": protocol_name(e["protocol_id"], e["protocol"]),
                    "ci": episode_ci(e["returns"], normalized_score=e["normalized_score"],
                                     r_random=e["r_random"], r_expert=e["r_expert"],
                                     reps=site.bootstrap_reps),
                    "returns_plot": f"/plots{url}/returns.svg?{q}" if e["returns"] else None,
                    "mcap": mcap_log(site, e["mcap_path"], f"{url}/mcap?{q}")})
    return out


def _score(row: dict[str, Any], provenance: dict[str, Any] | None, reps: int) -> dict[str, Any]:
    """The publish-time score, its protocol by name, and its interval from its episodes."""
    ev = (provenance or {}).get("evaluation")
    ev = ev if isinstance(ev, dict) else {}
    returns = ev.get("returns") if isinstance(ev.get("returns"), list) else None
    return {"normalized_score": iso(row.get("normalized_score")), "return_mean": iso(row.get("return_mean")),
            "n_episodes": row.get("n_episodes"), "protocol_id": row.get("protocol_id"),
            "protocol_name": protocol_name(row.get("protocol_id"), ev.get("protocol")),
            "ci": episode_ci(returns, normalized_score=row.get("normalized_score"),
                             r_random=ev.get("r_random"), r_expert=ev.get("r_expert"), reps=reps)}


def _problem(text: str | None) -> str | None:
    """The page's words for a file check's problem (the library's text names server paths)."""
    if text is None:
        return None
    kind = text.split(":", 1)[0]
    return FILE_PROBLEMS.get(kind, "it failed its check")


def _checked(site: Site, pid: PolicyId) -> tuple[Any, dict[str, Any], list[dict[str, Any]]]:
    """``(info or None, row, files with verified/problem)``: every file of the policy checked.

    :meth:`jumpstart_zoo.Registry.info` reads and verifies every listed file and reports each
    one's status; when its config or provenance fails (info raises), the site checks the files
    itself with the same verified read (:func:`~jumpstart_site.downloads.check_files`).
    """
    try:
        info = site.registry.info(pid)
    except (IntegrityError, ArtifactError):
        row = site.registry.resolve(pid)
        return None, row, check_files(site.registry, row)
    if not all("verified" in f for f in info.files):  # a library without per-file status
        return info, info.row, check_files(site.registry, info.row)
    files = [{"name": f["name"], "sha256": f["sha256"], "size": int(f["size"]),
              "verified": bool(f["verified"]),
              "problem": None if f["verified"] else _problem(f.get("problem"))} for f in info.files]
    return info, info.row, files


def _card(site: Site, policy_id: str, verified: bool) -> str | None:
    if not verified:
        return None
    try:
        return site.registry.card(policy_id)
    except (IntegrityError, ArtifactError):  # changed since the check: shown as unverified
        return None


def policy(site: Site, pid: PolicyId) -> dict[str, Any]:
    """Model card, config, provenance, files with their check, evaluations, tier, videos.

    Returns:
        A dict with ``policy_id``, ``requested``, ``url``, ``load`` (the ``jz.load`` lines),
        ``tier`` (its name) and ``tier_detail`` (:func:`jumpstart_site.tiers.policy_tier`),
        ``integrity`` (``{"ok", "failed": [names]}``), ``files`` (each with ``verified`` and
        ``problem``), ``score`` (publish-time score, protocol name and id, episode interval),
        ``videos`` (the verified preview, then the zoo's rollouts), ``fields``,
        ``hyperparameters``, ``config``, ``provenance``, ``card`` (None when unverified),
        ``evaluations`` and ``row``.

    Raises:
        InvalidPolicyId, PolicyNotFound: a bad or unknown id.
    """
    info, row, files = _checked(site, pid)
    policy_id = row["policy_id"]
    url = policy_url(policy_id)
    for f in files:
        f["url"] = (f"{url}/preview.mp4" if f["name"] == "preview.mp4"
                    else f"{url}/files/{quote(f['name'])}")
    ok = {f["name"]: f["verified"] for f in files}
    card = _card(site, policy_id, ok.get("README.md", False))
    provenance = info.provenance if info is not None else None
    evaluations = _evaluations(site, policy_id, url)
    clean = {k: iso(v) for k, v in row.items()}
    tier = policy_tier(site, row, provenance, evaluations)
    videos = []
    if ok.get("preview.mp4"):
        preview = next(f for f in files if f["name"] == "preview.mp4")
        videos.append({"kind": "preview", "name": "preview.mp4", "url": preview["url"],
                       "sha256": preview["sha256"], "episode": 0, "seed": None, "return": None,
                       "length": None})
    videos += [{"kind": "rollout", "sha256": None, **v} for v in policy_videos(site, row, policy_url)]
    parsed = parse_policy_id(policy_id)
    failed = [f["name"] for f in files if not f["verified"]]
    hyper = info.config["hyperparameters"] if info is not None else json.loads(row["hyperparameters"])
    return {"policy_id": policy_id, "requested": str(pid), "url": url,
            "dataset_url": dataset_url(row["dataset"]), "algorithm_url": algorithm_url(row["algorithm"]),
            "load": load_snippet(policy_id),
            "tier": tier["tier"], "tier_detail": tier, "site_protocol": site.protocol.id,
            "submission_id": parsed.number if parsed.kind == "sub" else None,
            "integrity": {"ok": not failed, "failed": failed},
            "score": _score(row, provenance, site.bootstrap_reps),
            "fields": {k: clean.get(k) for k in POLICY_FIELDS},
            "hyperparameters": hyper,
            "config": info.config if info is not None else None, "provenance": provenance,
            "card": card, "files": files, "videos": videos, "evaluations": evaluations, "row": clean}
