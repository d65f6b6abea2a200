"""Evaluation protocols: frozen, hashable, stored as files under ``manifests/protocols/``."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from jumpstart_zoo._resources import manifests_dir
from jumpstart_zoo.hashing import canonical_json, sha256_bytes

from .errors import ProtocolError

__all__ = ["Protocol", "STUDY_PROTOCOL", "load_protocol", "save_protocol", "protocols_dir",
           "list_protocols"]

PROTOCOL_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Protocol:
    """How a policy is evaluated. Same policy + same protocol ⇒ the same per-episode returns.

    Attributes:
        episodes: number of episodes; episode ``i`` is reset with seed ``seed + i``.
        seed: base seed. Episode ``i``'s reset seed ``seed + i`` also seeds the generator its
            actions are sampled with (``deterministic=False``), whatever ``num_envs``.
        env: ``"collection"`` = the dataset's ``env_spec`` (what the study evaluated on) or
            ``"eval"`` = Minari's ``eval_env_spec``.
        max_episode_steps: override of the env's time limit (None: the spec's own, or the
            collection recipe's).
        deterministic: greedy/mean actions (True) or samples from the policy (False; a policy
            without a stochastic mode acts deterministically and the result says so).
        num_envs: envs stepped together (batched ``act``).
        allow_env_mismatch: evaluate even if the env version differs from the dataset's.
        name: a label (not part of the id).
    """

    episodes: int = 100
    seed: int = 0
    env: Literal["collection", "eval"] = "collection"
    max_episode_steps: int | None = None
    deterministic: bool = True
    num_envs: int = 10
    allow_env_mismatch: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        for field, value in (("episodes", self.episodes), ("num_envs", self.num_envs)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ProtocolError(field, value, "a positive integer")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ProtocolError("seed", self.seed, "a non-negative integer")
        if self.env not in ("collection", "eval"):
            raise ProtocolError("env", self.env, "'collection' or 'eval'")
        m = self.max_episode_steps
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
            raise ProtocolError("max_episode_steps", m, "a positive integer or null")
        for field in ("deterministic", "allow_env_mismatch"):
            if not isinstance(getattr(self, field), bool):
                raise ProtocolError(field, getattr(self, field), "true or false")
        if not isinstance(self.name, str):
            raise ProtocolError("name", self.name, "a string")

    def fields(self) -> dict[str, Any]:
        """The fields that define the protocol (everything but ``name``)."""
        d = dataclasses.asdict(self)
        d.pop("name")
        return d

    @property
    def id(self) -> str:
        """Stable id: ``p-`` + the first 12 hex digits of the sha256 of the defining fields."""
        return "p-" + sha256_bytes(canonical_json(self.fields()))[:12]

    def to_dict(self) -> dict[str, Any]:
        """The file document: schema version, id, name, fields."""
        return {"schema_version": PROTOCOL_SCHEMA_VERSION, "id": self.id, "name": self.name,
                **self.fields()}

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
        unknown = sorted(set(body) - known)
        if unknown:
            raise ProtocolError(unknown[0], body[unknown[0]], "one of " + ", ".join(sorted(known)))
        proto = cls(**body)
        if "id" in doc and doc["id"] != proto.id:
            raise ProtocolError("id", doc["id"], f"{proto.id} (the hash of the fields in {source})")
        return proto


#: The study's protocol: final checkpoint, 100 episodes on the collection env, greedy actions.
STUDY_PROTOCOL = Protocol(name="jumpstart-study")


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
