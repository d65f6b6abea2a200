"""Evaluation protocols: frozen, hashable, stored as files under ``manifests/protocols/``."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from jumpstart_zoo._resources import manifests_dir
from jumpstart_zoo.hashing import canonical_json, sha256_bytes

from .errors import ProtocolError

__all__ = ["Protocol", "STUDY_PROTOCOL", "LEGACY_STUDY_PROTOCOL", "EPISODE_SELECTIONS",
           "load_protocol", "save_protocol", "protocols_dir", "list_protocols"]

PROTOCOL_SCHEMA_VERSION = 1


#: How the episodes that make the result are chosen (see :class:`Protocol`).
EPISODE_SELECTIONS = ("seeded-fixed", "first-to-finish")
#: Packages a protocol's ``library_versions`` may name.
VERSIONED_PACKAGES = ("gymnasium", "gymnasium-robotics", "ale-py", "minari", "mujoco", "torch",
                      "d3rlpy", "numpy")
#: Fields added after schema 1 was first written: left out of the id and the file while they
#: hold their defaults, so the ids of older protocols (``demo``, ``demo-atari``) do not change.
_OPTIONAL_FIELDS = {"episode_selection": "seeded-fixed", "time_limits": {}, "expert_overrides": {},
                    "library_versions": {}, "num_envs_by_algorithm": {}}
_MAX_TABLE = 1000
_MAX_SEED = 2**31 - 1


def _positive_int(v: Any, hi: int | None = None) -> bool:
    return (not isinstance(v, bool) and isinstance(v, int) and v >= 1
            and (hi is None or v <= hi))


def _check_table(field: str, table: Any, key_ok: Any, key_what: str, value_ok: Any,
                 value_what: str) -> None:
    """A ``{key: value}`` protocol table, every key and value checked (names the bad entry)."""
    expected = f"a JSON object of {key_what} → {value_what}"
    if not isinstance(table, dict) or len(table) > _MAX_TABLE:
        raise ProtocolError(field, table, expected + f" (at most {_MAX_TABLE} entries)")
    for key, value in table.items():
        if not isinstance(key, str) or not key_ok(key):
            raise ProtocolError(f"{field}.{key}", key, key_what)
        if not value_ok(value):
            raise ProtocolError(f"{field}.{key}", value, value_what)


@dataclass(frozen=True)
class Protocol:
    """How a policy is evaluated. Same policy + same protocol ⇒ the same per-episode returns.

    Attributes:
        episodes: number of episodes in the result.
        seed: base seed. Episode ``i`` (in the order episodes start) is reset with seed
            ``seed + i`` and, under ``deterministic=False``, samples its actions from a
            generator seeded with it, whatever ``num_envs``. ``None`` (only with
            ``first-to-finish``): unseeded, as the study's sweeps — the base seed is drawn from
            OS entropy for each evaluation and recorded in the result (``base_seed``) so the
            log can still be replayed.
        env: ``"collection"`` = the dataset's ``env_spec`` (what the study evaluated on) or
            ``"eval"`` = Minari's ``eval_env_spec``.
        max_episode_steps: override of the env's time limit for every dataset (None: the
            ``time_limits`` entry of the dataset's env family, else the spec's own limit, or
            the collection recipe's).
        deterministic: greedy/mean actions (True) or samples from the policy (False; a policy
            without a stochastic mode acts deterministically and the result says so).
        num_envs: envs stepped together (batched ``act``).
        allow_env_mismatch: evaluate even if the env version differs from the dataset's.
        episode_selection: ``"seeded-fixed"``: exactly episodes ``0..episodes-1`` run, each to
            its end, and all count (no bias towards short episodes). ``"first-to-finish"``
            (the study's ``evaluate_qlearning_vectorized``): every env restarts as soon as its
            episode ends; the result is the first ``episodes`` episodes to finish (ties within
            one batched step in env order) and the episodes still running then are discarded.
        time_limits: ``{env family: steps}`` time limits per catalog domain (``PointMaze``,
            ``Atari``, ...) replacing the env's own; families not named keep theirs.
        expert_overrides: ``{Minari id: R_expert}`` expert returns used instead of the
            dataset's mean episode return (the result says ``expert_reference: "override"``).
        library_versions: ``{package: version}`` the protocol's scores were made with (the
            study's ``uv.lock``); each that differs from the installed version is recorded in
            the result's ``requirement_mismatches``.
        num_envs_by_algorithm: ``{algorithm: envs}`` replacing ``num_envs`` for an algorithm
            (the study evaluated DT on one env, sequentially).
        name: a label (not part of the id).
    """

    episodes: int = 100
    seed: int | None = 0
    env: Literal["collection", "eval"] = "collection"
    max_episode_steps: int | None = None
    deterministic: bool = True
    num_envs: int = 10
    allow_env_mismatch: bool = False
    episode_selection: Literal["seeded-fixed", "first-to-finish"] = "seeded-fixed"
    time_limits: dict[str, int] = dataclasses.field(default_factory=dict)
    expert_overrides: dict[str, float] = dataclasses.field(default_factory=dict)
    library_versions: dict[str, str] = dataclasses.field(default_factory=dict)
    num_envs_by_algorithm: dict[str, int] = dataclasses.field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        from .spec_allowlist import DOMAIN_KWARGS, MAX_EPISODE_STEPS

        for field, value in (("episodes", self.episodes), ("num_envs", self.num_envs)):
            if not _positive_int(value):
                raise ProtocolError(field, value, "a positive integer")
        if self.episode_selection not in EPISODE_SELECTIONS:
            raise ProtocolError("episode_selection", self.episode_selection,
                                "one of " + ", ".join(repr(s) for s in EPISODE_SELECTIONS))
        s = self.seed
        if s is None:
            if self.episode_selection != "first-to-finish":
                raise ProtocolError("seed", s, "a non-negative integer (null, unseeded, only with "
                                    "episode_selection 'first-to-finish')")
        elif isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= _MAX_SEED:
            raise ProtocolError("seed", s, f"a non-negative integer up to {_MAX_SEED}"
                                + (" or null" if self.episode_selection == "first-to-finish" else ""))
        if self.env not in ("collection", "eval"):
            raise ProtocolError("env", self.env, "'collection' or 'eval'")
        m = self.max_episode_steps
        if m is not None and not _positive_int(m, MAX_EPISODE_STEPS):
            raise ProtocolError("max_episode_steps", m,
                                f"a positive integer up to {MAX_EPISODE_STEPS} or null")
        for field in ("deterministic", "allow_env_mismatch"):
            if not isinstance(getattr(self, field), bool):
                raise ProtocolError(field, getattr(self, field), "true or false")
        if not isinstance(self.name, str):
            raise ProtocolError("name", self.name, "a string")
        domains = sorted(DOMAIN_KWARGS)
        _check_table("time_limits", self.time_limits, lambda k: k in DOMAIN_KWARGS,
                     "an env family, one of " + ", ".join(domains),
                     lambda v: _positive_int(v, MAX_EPISODE_STEPS),
                     f"a positive integer up to {MAX_EPISODE_STEPS}")
        _check_table("expert_overrides", self.expert_overrides,
                     lambda k: 0 < len(k) <= 200 and k.count("/") >= 1,
                     "a Minari dataset id (namespace/name-vN)", _finite, "a finite number")
        _check_table("library_versions", self.library_versions,
                     lambda k: k in VERSIONED_PACKAGES, "one of " + ", ".join(VERSIONED_PACKAGES),
                     lambda v: isinstance(v, str) and 0 < len(v) <= 40, "a version string")
        from jumpstart_zoo.ids import ALGORITHMS

        _check_table("num_envs_by_algorithm", self.num_envs_by_algorithm,
                     lambda k: k in ALGORITHMS, "an algorithm, one of " + ", ".join(ALGORITHMS),
                     _positive_int, "a positive integer")

    def __hash__(self) -> int:
        return hash(self.id)

    def fields(self) -> dict[str, Any]:
        """The fields that define the protocol: everything but ``name``.

        The fields added since schema 1 was first written appear only where they differ from
        their defaults, so older protocols keep their ids.
        """
        d = dataclasses.asdict(self)
        d.pop("name")
        for key, default in _OPTIONAL_FIELDS.items():
            if d[key] == default:
                d.pop(key)
        return d

    @property
    def id(self) -> str:
        """Stable id: ``p-`` + the first 12 hex digits of the sha256 of the defining fields."""
        return "p-" + sha256_bytes(canonical_json(self.fields()))[:12]

    def to_dict(self) -> dict[str, Any]:
        """The file document: schema version, id, name, fields."""
        return {"schema_version": PROTOCOL_SCHEMA_VERSION, "id": self.id, "name": self.name,
                **self.fields()}

    def envs_for(self, algorithm: str) -> int:
        """Envs stepped together for a policy of ``algorithm``."""
        return self.num_envs_by_algorithm.get(algorithm, self.num_envs)

    def time_limit(self, domain: str) -> int | None:
        """The time limit this protocol sets for an env family (None: the env's own)."""
        return self.max_episode_steps or self.time_limits.get(domain)

    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "protocol") -> Protocol:
        """Rebuild from :meth:`to_dict` output.

        Raises:
            ProtocolError: unknown/missing fields, bad values, or an ``id`` that does not match.
        """
        if not isinstance(doc, dict):
            raise ProtocolError("file", source, "a JSON object")
        if doc.get("schema_version") != PROTOCOL_SCHEMA_VERSION:
            raise ProtocolError("schema_version", doc.get("schema_version"), str(PROTOCOL_SCHEMA_VERSION))
        known = {f.name for f in dataclasses.fields(cls)}
        body = {k: v for k, v in doc.items() if k not in ("schema_version", "id")}
        unknown = sorted((k for k in body if k not in known), key=str)
        if unknown:
            raise ProtocolError(str(unknown[0]), body[unknown[0]], "one of " + ", ".join(sorted(known)))
        proto = cls(**body)
        if "id" in doc and doc["id"] != proto.id:
            raise ProtocolError("id", doc["id"], f"{proto.id} (the hash of the fields in {source})")
        return proto


def _finite(v: Any) -> bool:
    try:
        return not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
    except OverflowError:
        return False


def protocols_dir() -> Path:
    """``manifests/protocols/``."""
    return manifests_dir() / "protocols"


def save_protocol(protocol: Protocol, path: str | Path | None = None) -> Path:
    """Write a protocol file (default ``manifests/protocols/<name or id>.json``)."""
    path = Path(path) if path else protocols_dir() / f"{protocol.name or protocol.id}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(protocol.to_dict(), indent=1) + "\n")
    return path


def load_protocol(name_or_path: str | Path) -> Protocol:
    """A protocol by file path, by name under ``manifests/protocols/``, or by id.

    Raises:
        ProtocolError: no such protocol, or the file is malformed (names the field).
    """
    p = Path(name_or_path)
    if not p.is_file():
        candidates = {q.stem: q for q in protocols_dir().glob("*.json")}
        if str(name_or_path) in candidates:
            p = candidates[str(name_or_path)]
        else:
            for q in candidates.values():
                try:
                    if json.loads(q.read_text()).get("id") == str(name_or_path):
                        p = q
                        break
                except json.JSONDecodeError:
                    continue
            else:
                raise ProtocolError("protocol", str(name_or_path),
                                    "a file or one of " + ", ".join(sorted(candidates)))
    try:
        doc = json.loads(p.read_text())
    except (ValueError, RecursionError) as exc:  # invalid JSON, not UTF-8, nested too deeply
        why = str(exc) if isinstance(exc, ValueError) else "nested too deeply"
        raise ProtocolError("file", str(p), f"valid UTF-8 JSON ({why[:200]})") from None
    return Protocol.from_dict(doc, str(p))


def list_protocols() -> dict[str, Protocol]:
    """Every protocol file under ``manifests/protocols/`` by name."""
    return {q.stem: load_protocol(q) for q in sorted(protocols_dir().glob("*.json"))}


#: The study's protocol as this harness scores it (``manifests/protocols/jumpstart-study.json``):
#: the collection env, PointMaze limited to 10,000 steps, 100 seeded episodes on 10 envs all of
#: which count, the 8 PointMaze expert overrides, the study's locked library versions.
STUDY_PROTOCOL = load_protocol("jumpstart-study")
#: The study's own selection (``jumpstart-study-legacy.json``): unseeded, the first 100 episodes
#: to finish on 10 envs, the running ones discarded.
LEGACY_STUDY_PROTOCOL = load_protocol("jumpstart-study-legacy")
