"""Audit an evaluation log against the result it claims.

Two levels:

- plain ``audit(path)`` is a **consistency check only**: it recomputes every return from the
  logged rewards and checks the log agrees with itself (lengths, seeds, boundary records, the
  score from the logged references). A forger who edits the log consistently passes it; it
  proves nothing about the policy, the env or the references.
- ``audit(path, replay=True)`` **proves the claim**: it requires the sha256 of all four
  artifact files, reloads the policy from the zoo (every file verified, and equal to the log's
  hashes), rebuilds the env under the logged protocol, recomputes the references from scratch
  (the random-policy episodes from their seeds, R_expert from the local dataset; never the
  cache), re-runs every episode and compares, step by step, action, reward, observation and the
  terminated/truncated flags, then per episode length and return, and finally recomputes the
  normalized score. The dataset name and content hash, env spec and recipe in the log must equal
  what was rebuilt. Each mismatch is one problem naming what differs.

Both levels also check the **Foxglove view** (:mod:`eval_harness.foxglove_audit`): every
message of ``/episode/reward`` (values, returns so far, actions, observations), ``/episode/log``
(starts, ends with their returns and lengths) and ``/camera`` (frames per filmed episode), and
their timeline, against ``/steps`` and ``/episode``, and no channel the logger does not write.
Under replay the view is checked first and ``/steps`` is then proven against the replayed
episodes, so what a person plots is what the replay re-derived.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import AuditError
from .foxglove_audit import audit_view
from .mcap_log import LoggedRun, read_log
from .protocol import STUDY_PROTOCOL, Protocol
from .references import References

__all__ = ["AuditReport", "audit", "ARTIFACT_NAMES"]

#: The artifact files a replayable log must hash.
ARTIFACT_NAMES = ("config.json", "model.safetensors", "provenance.json", "README.md")
_HEX64 = re.compile(r"[0-9a-f]{64}")
_REL = 1e-12
#: The time limit replay allows when the env has none of its own (the study's longest, Atari's).
MAX_REPLAY_EPISODE_STEPS = 27_000


@dataclass
class AuditReport:
    """A passed audit.

    Attributes:
        path: the log.
        policy_id: the evaluated policy.
        episodes: episodes checked.
        steps: steps checked.
        replayed: whether the claim was re-derived (policy, env, references, every step).
        normalized_score: the claimed score (recomputed and equal, when replayed).
    """

    path: str
    policy_id: str
    episodes: int
    steps: int
    replayed: bool
    normalized_score: float | None


def _close(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is b
    return math.isclose(float(a), float(b), rel_tol=_REL, abs_tol=1e-12)


def _check_episode(log: LoggedRun, i: int, claimed_return: float, length: int, seed: int) -> list[str]:
    steps = log.steps.get(i, [])
    if not steps:
        return [f"episode {i}: no steps logged"]
    problems: list[str] = []
    if [s["t"] for s in steps] != list(range(len(steps))):
        problems.append(f"episode {i}: logged steps are not contiguous 0..{len(steps) - 1}")
    total = 0.0
    for s in steps:
        total += s["reward"]
    if total != claimed_return:
        problems.append(f"episode {i}: logged rewards sum to {total!r}, the result claims "
                        f"{claimed_return!r}")
    if len(steps) != length:
        problems.append(f"episode {i}: {len(steps)} steps logged, the result claims {length}")
    last = steps[-1]
    if not (last["terminated"] or last["truncated"]):
        problems.append(f"episode {i}: the last logged step neither terminates nor truncates")
    early = [s["t"] for s in steps[:-1] if s["terminated"] or s["truncated"]]
    if early:
        problems.append(f"episode {i}: step {early[0]} ends the episode but steps follow it")
    record = log.episodes.get(i)
    if record is None:
        problems.append(f"episode {i}: no episode-boundary record")
    elif (record["seed"] != seed or record["return"] != claimed_return
          or record["length"] != length or record["terminated"] != last["terminated"]):
        problems.append(f"episode {i}: boundary record (seed {record['seed']}, return "
                        f"{record['return']!r}, length {record['length']}, terminated "
                        f"{record['terminated']}) disagrees with the result and steps")
    return problems


def _check_references(log: LoggedRun, claimed: dict[str, Any]) -> list[str]:
    """The result's r_random/r_expert against the logged references document."""
    refs = log.evaluation_json("references")
    if refs is None:
        return []
    problems: list[str] = []
    randoms = refs.get("random_returns")
    if not isinstance(randoms, list) or not randoms or not all(
            isinstance(r, int | float) and not isinstance(r, bool) for r in randoms):
        problems.append("references: random_returns is not a non-empty list of numbers")
    elif not _close(refs.get("r_random"), float(np.mean(randoms))):
        problems.append(f"references: r_random {refs.get('r_random')!r} is not the mean of its "
                        f"{len(randoms)} random_returns ({float(np.mean(randoms))!r})")
    for key in ("r_random", "r_expert"):
        if key in claimed and not _close(claimed[key], refs.get(key)):
            problems.append(f"{key}: the result claims {claimed[key]!r}, the logged references "
                            f"{refs.get(key)!r}")
    if log.evaluation.get("dataset_sha256") not in (None, refs.get("dataset_sha256")):
        problems.append("references: computed from dataset sha256 "
                        f"{refs.get('dataset_sha256')}, the log's dataset is "
                        f"{log.evaluation['dataset_sha256']}")
    return problems


def _check_claimed_ids(log: LoggedRun, claimed: dict[str, Any], protocol_doc: dict[str, Any],
                       protocol: Protocol) -> list[str]:
    """The result's copies of the protocol, its id and the env id against the evaluation record."""
    problems = []
    theirs = claimed.get("protocol", protocol_doc)
    problems += [_differs(f"result protocol {field} (the evaluation record's)",
                          theirs.get(field, "(absent)"), protocol_doc.get(field, "(absent)"))
                 for field in sorted(set(theirs) | set(protocol_doc), key=str)
                 if theirs.get(field, "(absent)") != protocol_doc.get(field, "(absent)")]
    if "protocol_id" in claimed and claimed["protocol_id"] != protocol.id:
        problems.append(_differs("result protocol_id (the id of the logged protocol)",
                                 claimed["protocol_id"], protocol.id))
    env_id = (log.evaluation_json("env_spec") or {}).get("id")
    if "env_id" in claimed and claimed["env_id"] != env_id:
        problems.append(_differs("result env_id (the logged env spec's id)", claimed["env_id"],
                                 env_id))
    return problems


def _check_selection(log: LoggedRun, claimed: dict[str, Any], protocol: Protocol) -> list[str]:
    """The result's episodes against the protocol's selection rule and seeds.

    ``seeded-fixed``: episodes ``0..n-1`` and nothing else logged. ``first-to-finish``: the
    result's episodes are the first ``n`` boundary records in log order; every other logged
    episode is listed as discarded and none of them ended.
    """
    problems: list[str] = []
    returns, seeds = claimed["returns"], claimed["seeds"]
    ids = claimed.get("episode_ids", list(range(len(returns))))
    if len(set(ids)) != len(ids):
        problems.append("result episode_ids repeat an episode")
    discarded = claimed.get("discarded_episodes", [])
    if protocol.episode_selection == "seeded-fixed":
        if ids != list(range(len(returns))) or discarded:
            problems.append("a seeded-fixed result must hold episodes 0..n-1 and discard none")
    else:
        finished = list(log.episodes)
        if ids != finished[:len(ids)] or len(finished) != len(ids):
            problems.append(f"first-to-finish: the result's episodes {ids[:10]} are not the "
                            f"episodes in the order the log records them finishing "
                            f"{finished[:10]}")
        if set(discarded) & set(ids):
            problems.append("first-to-finish: an episode is both in the result and discarded")
        for i in discarded:
            steps = log.steps.get(i, [])
            if steps and (steps[-1]["terminated"] or steps[-1]["truncated"]):
                problems.append(f"episode {i}: discarded as still running, but its last logged "
                                "step ends it")
    extra = sorted(set(log.steps) - set(ids) - set(discarded))
    if extra:
        problems.append(f"episodes {extra} are logged but not in the result")
    base = protocol.seed if protocol.seed is not None else claimed.get("base_seed")
    if base is None:
        problems.append("the protocol is unseeded (seed null) but the result records no base_seed")
    elif protocol.seed is not None and claimed.get("base_seed", base) != base:
        problems.append(f"result base_seed {claimed['base_seed']} is not the protocol's seed {base}")
    elif seeds != [base + i for i in ids]:
        problems.append("episode seeds are not the base seed + the episode index")
    return problems


def _check_log(log: LoggedRun) -> list[str]:
    """Consistency of the log with itself (see the module docstring: not a proof)."""
    problems: list[str] = []
    claimed = log.result
    returns, lengths, seeds = claimed["returns"], claimed["lengths"], claimed["seeds"]
    ids = claimed.get("episode_ids", list(range(len(returns))))
    for k, claimed_return in enumerate(returns):
        problems += _check_episode(log, ids[k], claimed_return, lengths[k], seeds[k])
    protocol_doc = log.evaluation_json("protocol")
    protocol = Protocol.from_dict(protocol_doc, "log")
    problems += _check_claimed_ids(log, claimed, protocol_doc, protocol)
    if len(returns) != protocol.episodes:
        problems.append(f"the result has {len(returns)} episodes, the protocol {protocol.episodes}")
    problems += _check_selection(log, claimed, protocol)
    problems += _check_references(log, claimed)
    if returns:
        mean = sum(returns) / len(returns)
        if not math.isclose(mean, claimed["return_mean"], rel_tol=_REL, abs_tol=1e-9):
            problems.append(f"return_mean {claimed['return_mean']!r} != mean of returns {mean!r}")
        std = float(np.std(returns))
        if claimed.get("return_std") is not None and not math.isclose(
                std, claimed["return_std"], rel_tol=1e-9, abs_tol=1e-9):
            problems.append(f"return_std {claimed['return_std']!r} != std of returns {std!r}")
        lo, hi, score = claimed.get("r_random"), claimed.get("r_expert"), claimed["normalized_score"]
        withheld = (log.evaluation_json("references") or {}).get("expert_not_comparable")
        if withheld:  # R_expert belongs to another time limit: no score may be claimed
            if score is not None:
                problems.append(f"normalized_score {score!r} is claimed but the logged references "
                                f"say R_expert does not apply: {str(withheld)[:200]}")
        elif lo is not None and hi is not None and hi != lo:
            want = (mean - lo) / (hi - lo)
            if score is None or not _close(score, want):
                problems.append(f"normalized_score {score!r} != (mean − r_random)/(r_expert − "
                                f"r_random) = {want!r}")
        elif score is not None:
            absent = [k for k in ("r_random", "r_expert") if claimed.get(k) is None]
            problems.append(f"normalized_score {score!r} is claimed but the result has "
                            + (f"no {' or '.join(absent)}" if absent else "r_random == r_expert"))
    return problems


def _check_artifacts(log: LoggedRun) -> list[str]:
    arts = log.artifacts
    missing = [n for n in ARTIFACT_NAMES if n not in arts]
    problems = ([f"artifacts record lacks {', '.join(missing)}: nothing to compare them with"]
                if missing else [])
    problems += [f"artifacts: {name} sha256 {str(sha)[:80]!r} is not 64 lower-case hex digits"
                 for name, sha in arts.items() if name in ARTIFACT_NAMES and not _HEX64.fullmatch(sha)]
    extra = sorted(set(arts) - set(ARTIFACT_NAMES))
    if extra:
        problems.append(f"artifacts record names unknown files {extra}")
    return problems


def _differs(what: str, claimed: Any, recomputed: Any) -> str:
    def show(v: Any) -> str:
        text = v if isinstance(v, str) else json.dumps(v, sort_keys=True)
        return text if len(text) <= 100 else text[:97] + "..."

    return f"{what}: log claims {show(claimed)}, recomputed {show(recomputed)}"


def _compare_records(log: LoggedRun, again: LoggedRun, provenance: dict[str, Any]) -> list[str]:
    """Artifacts, dataset, env spec, recipe and references: claim vs what replay rebuilt."""
    problems = [_differs(f"file {name} sha256", log.artifacts.get(name), sha)
                for name, sha in again.artifacts.items()
                if name in log.artifacts and log.artifacts[name] != sha]
    ev, new = log.evaluation, again.evaluation
    if ev["policy_id"] != new["policy_id"]:
        problems.append(_differs("policy_id", ev["policy_id"], new["policy_id"]))
    if ev["dataset"] != new["dataset"]:
        problems.append(f"dataset: log claims {ev['dataset']}, the policy's provenance names "
                        f"{new['dataset']}")
    if ev.get("dataset_sha256") != new["dataset_sha256"]:
        problems.append(_differs("dataset_sha256 (content hash of the local dataset)",
                                 ev.get("dataset_sha256"), new["dataset_sha256"]))
    trained = (provenance.get("dataset") or {}).get("sha256")
    if trained is not None and ev.get("dataset_sha256") not in (None, trained):
        problems.append(f"dataset_sha256: log claims {ev['dataset_sha256']}, the policy was "
                        f"trained on {trained}")
    for key in ("env_spec", "recipe"):
        claimed, rebuilt = log.evaluation_json(key), again.evaluation_json(key)
        if claimed != rebuilt:
            fields = sorted(set(claimed) | set(rebuilt), key=str)
            problems += [_differs(f"{key} {field}", claimed.get(field, "(absent)"),
                                  rebuilt.get(field, "(absent)"))
                         for field in fields if claimed.get(field) != rebuilt.get(field)]
    refs, fresh = log.evaluation_json("references"), again.evaluation_json("references")
    if refs is None:
        problems.append("references: the log has no references record to compare")
        refs = {}
    for key in ("r_random", "r_expert", "random_seeds", "random_returns", "method",
                "expert_reference", "r_expert_dataset_mean", "expert_dataset", "expert_dataset_sha256",
                "expert_not_comparable"):
        if refs.get(key, References.__dataclass_fields__[key].default) != fresh.get(key):
            problems.append(_differs(key if key.startswith("r_") else f"references {key}",
                                     refs.get(key), fresh[key]))
    return problems


def _compare_steps(log: LoggedRun, again: LoggedRun) -> list[str]:
    problems: list[str] = []
    claimed, redone = log.result, again.result
    for i, steps in sorted(log.steps.items()):
        other = again.steps.get(i, [])
        for a, b in zip(steps, other, strict=False):
            where = f"episode {i}, step {a['t']}"
            if a["action"].dtype != b["action"].dtype or not np.array_equal(a["action"], b["action"]):
                problems.append(f"{where}: replayed action {b['action'].tolist()} != logged "
                                f"{a['action'].tolist()}")
            elif (a["observation"].dtype != b["observation"].dtype
                  or not np.array_equal(a["observation"], b["observation"])):
                problems.append(f"{where}: replayed observation differs from the logged one")
            elif a["reward"] != b["reward"]:
                problems.append(f"{where}: replayed reward {b['reward']!r} != logged {a['reward']!r}")
            elif (a["terminated"], a["truncated"]) != (b["terminated"], b["truncated"]):
                problems.append(f"{where}: replayed terminated/truncated {b['terminated']}/"
                                f"{b['truncated']} != logged {a['terminated']}/{a['truncated']}")
            else:
                continue
            break  # one problem per episode: later steps follow from the first difference
        else:
            if len(other) != len(steps):
                problems.append(f"episode {i}: replay ran {len(other)} steps, the log has {len(steps)}")
    for key in ("lengths", "returns"):
        for i, (c, r) in enumerate(zip(claimed[key], redone[key], strict=False)):
            if c != r:
                problems.append(_differs(f"episode {i} {key[:-1]}", c, r))
    for key in ("r_random", "r_expert"):  # the result's own copies (same text dedupes)
        if not _close(claimed.get(key), redone[key]):
            problems.append(_differs(key, claimed.get(key), redone[key]))
    if not _close(claimed["normalized_score"], redone["normalized_score"]):
        problems.append(_differs("normalized_score (from the recomputed references)",
                                 claimed["normalized_score"], redone["normalized_score"]))
    return problems + _compare_result(claimed, redone)


_COMPARED = ("returns", "lengths", "r_random", "r_expert", "normalized_score")


def _compare_result(claimed: dict[str, Any], redone: dict[str, Any]) -> list[str]:
    """Every other key of the result record: the log's claim against the replay's own result."""
    problems = []
    for key in sorted((set(claimed) | set(redone)) - set(_COMPARED)):
        c, r = claimed.get(key, "(absent)"), redone.get(key, "(absent)")
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (c, r))
        if (not _close(c, r)) if numbers else c != r:
            problems.append(_differs(f"result {key}", c, r))
    return problems


def _replay_cost(log: LoggedRun, protocol: Protocol) -> list[str]:
    """Refuse a replay costlier than the study's (the log's protocol picks what replay runs).

    More than the study's episode count, or a time limit (``max_episode_steps`` or the env
    family's ``time_limits`` entry) above both the env's own and the study protocol's for that
    family (``allow_long`` lifts this).
    """
    from .envs import env_info

    problems = []
    if protocol.episodes > STUDY_PROTOCOL.episodes:
        problems.append(f"the log's protocol asks replay to run {protocol.episodes} episodes, over "
                        f"the study's {STUDY_PROTOCOL.episodes}; pass allow_long (--allow-long) "
                        "to replay it anyway")
    if protocol.max_episode_steps is not None or protocol.time_limits:
        dataset = log.evaluation["dataset"]
        asked = env_info(dataset, protocol).max_episode_steps
        own = env_info(dataset, dataclasses.replace(protocol, max_episode_steps=None,
                                                    time_limits={})).max_episode_steps
        domain = env_info(dataset, protocol).domain
        limit = max(own or MAX_REPLAY_EPISODE_STEPS, STUDY_PROTOCOL.time_limits.get(domain, 0))
        if asked is not None and asked > limit:
            field = ("max_episode_steps" if protocol.max_episode_steps is not None
                     else f"time_limits.{domain}")
            problems.append(f"the log's protocol sets {field} {asked}, over the env's own limit "
                            f"{limit} (or the study's for {domain}); pass allow_long "
                            "(--allow-long) to replay it anyway")
    return problems


def _replay(log: LoggedRun, zoo: Any, path: str, allow_long: bool = False) -> list[str]:
    from jumpstart_zoo.errors import IntegrityError
    from jumpstart_zoo.ids import parse_policy_id
    from jumpstart_zoo.registry.registry import registry_for

    from .evaluate import evaluate

    problems = _check_artifacts(log)
    pid = log.evaluation["policy_id"]
    protocol = Protocol.from_dict(json.loads(log.evaluation["protocol"]), path)
    if not allow_long and (too_long := _replay_cost(log, protocol)):
        return problems + too_long
    with tempfile.TemporaryDirectory() as tmp:
        try:
            # an empty references cache: the references are recomputed, never read back
            result = evaluate(pid, protocol, zoo=zoo, mcap_path=Path(tmp) / "replay.mcap",
                              references_cache=Path(tmp) / "references.json", progress=False,
                              base_seed=log.result.get("base_seed"), mcap_lite=True)
        except IntegrityError as exc:
            return problems + [f"file {Path(exc.path).name} was modified since publication: {exc}"]
        again = read_log(str(result.mcap_path))
    provenance = registry_for(zoo, parse_policy_id(pid).revision).info(pid).provenance
    problems += _compare_records(log, again, provenance) + _compare_steps(log, again)
    return list(dict.fromkeys(problems))  # one line per distinct problem, in order


def audit(path: str | Path, *, replay: bool = False, zoo: Any = None,
          allow_long: bool = False) -> AuditReport:
    """Check an evaluation log against the result it claims.

    Args:
        path: the MCAP log.
        replay: prove the claim (see the module docstring): reload the policy (all four files
            verified and equal to the log's sha256), rebuild env and references from scratch,
            re-run every episode and compare every step, length, flag and the score. Without
            it the audit is a consistency check of the log with itself only. Either way the
            Foxglove channels must show exactly the logged steps and records.
        zoo: where to reload the policy from (replay only).
        allow_long: replay a protocol of more than the study's 100 episodes, or with a time
            limit above the env's own (refused by default: the log picks what replay runs).

    Raises:
        McapFormatError: not an MCAP evaluation log, truncated, or a record of the wrong shape.
        AuditError: any mismatch; ``problems`` names each episode, step, file or field.
    """
    log = read_log(path)
    problems = _check_log(log) + audit_view(path, log)
    if not problems and replay:
        problems = _replay(log, zoo, str(path), allow_long)
    if problems:
        raise AuditError(str(path), problems)
    return AuditReport(path=str(path), policy_id=log.evaluation["policy_id"],
                       episodes=len(log.result["returns"]),
                       steps=sum(len(s) for s in log.steps.values()), replayed=replay,
                       normalized_score=log.result.get("normalized_score"))
