"""Audit an evaluation log against the result it claims.

Recompute every return from the logged rewards and, with ``replay``, re-run each episode
from its logged seed and compare actions and rewards.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import AuditError
from .mcap_log import LoggedRun, read_log
from .protocol import Protocol

__all__ = ["AuditReport", "audit"]


@dataclass
class AuditReport:
    """A passed audit.

    Attributes:
        path: the log.
        policy_id: the evaluated policy.
        episodes: episodes checked.
        steps: steps checked.
        replayed: whether episodes were re-run and compared step by step.
        normalized_score: the (verified) claimed score.
    """

    path: str
    policy_id: str
    episodes: int
    steps: int
    replayed: bool
    normalized_score: float | None


def _check_log(log: LoggedRun) -> list[str]:
    problems: list[str] = []
    claimed = log.result
    returns, lengths, seeds = claimed["returns"], claimed["lengths"], claimed["seeds"]
    for i, claimed_return in enumerate(returns):
        steps = log.steps.get(i, [])
        if not steps:
            problems.append(f"episode {i}: no steps logged")
            continue
        if [s["t"] for s in steps] != list(range(len(steps))):
            problems.append(f"episode {i}: logged steps are not contiguous 0..{len(steps) - 1}")
        total = 0.0
        for s in steps:
            total += s["reward"]
        if total != claimed_return:
            problems.append(f"episode {i}: logged rewards sum to {total!r}, the result claims "
                            f"{claimed_return!r}")
        if len(steps) != lengths[i]:
            problems.append(f"episode {i}: {len(steps)} steps logged, the result claims {lengths[i]}")
        last = steps[-1]
        if not (last["terminated"] or last["truncated"]):
            problems.append(f"episode {i}: the last logged step neither terminates nor truncates")
        record = log.episodes.get(i)
        if record is None:
            problems.append(f"episode {i}: no episode-boundary record")
        elif record["seed"] != seeds[i] or record["return"] != claimed_return:
            problems.append(f"episode {i}: boundary record (seed {record['seed']}, return "
                            f"{record['return']!r}) disagrees with the result")
    extra = sorted(set(log.steps) - set(range(len(returns))))
    if extra:
        problems.append(f"episodes {extra} are logged but not in the result")
    protocol = Protocol.from_dict(json.loads(log.evaluation["protocol"]), "log")
    if len(returns) != protocol.episodes:
        problems.append(f"the result has {len(returns)} episodes, the protocol {protocol.episodes}")
    if seeds != [protocol.seed + i for i in range(len(seeds))]:
        problems.append("episode seeds are not protocol.seed + i")
    if returns:
        mean = sum(returns) / len(returns)
        if not math.isclose(mean, claimed["return_mean"], rel_tol=1e-12, abs_tol=1e-9):
            problems.append(f"return_mean {claimed['return_mean']!r} != mean of returns {mean!r}")
        lo, hi, score = claimed.get("r_random"), claimed.get("r_expert"), claimed.get("normalized_score")
        if lo is not None and hi is not None and hi != lo:
            want = (mean - lo) / (hi - lo)
            if score is None or not math.isclose(score, want, rel_tol=1e-12, abs_tol=1e-12):
                problems.append(f"normalized_score {score!r} != (mean − r_random)/(r_expert − "
                                f"r_random) = {want!r}")
    return problems


def _replay(log: LoggedRun, zoo: Any, path: str) -> list[str]:
    import jumpstart_zoo as jz
    from jumpstart_zoo.errors import IntegrityError

    from .evaluate import evaluate

    pid = log.evaluation["policy_id"]
    try:
        card = jz.info(pid, zoo=zoo)
        current = {f["name"]: f["sha256"] for f in card.files}
        jz.load(pid, zoo=zoo)
    except IntegrityError as exc:
        return [f"file {exc.path} was modified since publication: {exc}"]
    problems = [f"file {name}: sha256 {current.get(name)} now, {sha} in the log"
                for name, sha in log.artifacts.items() if current.get(name) != sha]
    if problems:
        return problems
    protocol = Protocol.from_dict(json.loads(log.evaluation["protocol"]), path)
    with tempfile.TemporaryDirectory() as tmp:
        again = read_log(evaluate(pid, protocol, zoo=zoo, mcap_path=Path(tmp) / "replay.mcap",
                                  progress=False).mcap_path)
    for i, steps in sorted(log.steps.items()):
        other = again.steps.get(i, [])
        if len(other) != len(steps):
            problems.append(f"episode {i}: replay ran {len(other)} steps, the log has {len(steps)}")
            continue
        for a, b in zip(steps, other, strict=True):
            if not np.array_equal(a["action"], b["action"]):
                problems.append(f"episode {i}, step {a['t']}: replayed action differs from the log")
                break
            if a["reward"] != b["reward"]:
                problems.append(f"episode {i}, step {a['t']}: replayed reward {b['reward']!r} != "
                                f"logged {a['reward']!r}")
                break
    return problems


def audit(path: str | Path, *, replay: bool = False, zoo: Any = None) -> AuditReport:
    """Check an evaluation log against the result it claims.

    Args:
        path: the MCAP log.
        replay: also reload the policy (files verified against the log's sha256) and re-run every
            episode from its seed, comparing actions and rewards step by step.
        zoo: where to reload the policy from (replay only).

    Raises:
        McapFormatError: not an MCAP evaluation log, or truncated.
        AuditError: any mismatch; ``problems`` names each episode or file.
    """
    log = read_log(path)
    problems = _check_log(log)
    if not problems and replay:
        problems = _replay(log, zoo, str(path))
    if problems:
        raise AuditError(str(path), problems)
    return AuditReport(path=str(path), policy_id=log.evaluation["policy_id"],
                       episodes=len(log.result["returns"]),
                       steps=sum(len(s) for s in log.steps.values()), replayed=replay,
                       normalized_score=log.result.get("normalized_score"))
