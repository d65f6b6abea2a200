"""Auditing the Foxglove view of a log: every channel a viewer shows, against ``/steps``.

The per-step channels of :mod:`eval_harness.foxglove_channels` are what a person plots and
watches, so a log whose ``/steps`` are honest but whose ``/episode/reward`` shows other rewards
must not pass ``audit``. :func:`audit_view` reads the log a second time, through the reader's
own bounded record stream (:func:`~eval_harness.mcap_read.scan_log`; the two passes' sha256
must agree, so both saw the same bytes), and checks every message on those channels against
the steps and boundary records :func:`~eval_harness.mcap_read.read_log` returned:

- ``/episode/reward``, one message per logged step: ``value`` is the step's reward, ``return``
  the float64 return so far in step order (what the logger sums), ``episode``, ``t`` and
  ``env`` the step's, ``action`` the flattened action and ``observation`` the flattened policy
  input (present exactly when it has at most
  :data:`~eval_harness.foxglove_channels.MAX_OBSERVATION_VALUES` numbers), each number equal
  to the logged value in the logged dtype; older logs' ``/episode/action`` and
  ``/episode/observation`` (``values``) likewise;
- ``/episode/log``: one "start" message per episode with steps and one "end" message per
  boundary record, each the very ``foxglove.Log`` document the logger writes (the end's text
  carries the record's return, length and how it ended);
- ``/camera``: frame ``j`` of episode ``k`` shown at the time of its step ``j``; the episodes
  with frames are the first ``V`` episodes (what ``--video-episodes V`` records), each with
  exactly one frame after reset and one after each logged step;
- the timeline: every message at ``t0 + k * span + t * dt`` for one ``t0``, ``span > 0`` and
  ``dt > 0`` (step ``t`` of episode ``k``; a start at ``t = 0``, an end at ``t = length``), and
  ``publish_time == log_time``;
- and no channel on a topic the logger does not write.

A message whose JSON is malformed (not an object, a field missing or of the wrong type) is a
:class:`~eval_harness.errors.McapFormatError`; a message that shows something else than the
log's records is a problem line (the first per channel and episode) for the audit's
:class:`~eval_harness.errors.AuditError`. Memory beyond what ``read_log`` holds: one chunk at
a time, a few dozen bytes per step (which steps each channel showed, the returns so far) and
8 bytes per frame. Time: a second read of the log plus the JSON decode of every view message.
``audit --replay`` runs this check before it replays, and the replay then proves ``/steps``
itself, so the view is checked against the replayed episodes too.
"""

from __future__ import annotations

import re
from array import array
from itertools import accumulate
from pathlib import Path
from typing import Any

import numpy as np

from .errors import McapFormatError
from .foxglove_channels import MAX_OBSERVATION_VALUES, TOPICS
from .mcap_format import is_int, loads_json
from .mcap_read import LoggedRun, scan_log

__all__ = ["audit_view", "AUDITED_TOPICS"]

#: Every topic a log may hold: the audit's records and the Foxglove view of them.
AUDITED_TOPICS = ("/steps", "/episode", *TOPICS)
_STEP_TOPICS = ("/episode/reward", "/episode/action", "/episode/observation")
#: The fields each per-step topic's messages may have.
_KEYS = {"/episode/reward": {"value", "return", "episode", "t", "env", "action", "observation"},
         "/episode/action": {"values", "episode", "t"},
         "/episode/observation": {"values", "episode", "t"}}
_LOG_TEXT = re.compile(r"episode (-?\d{1,18}) (start|end)\b")
_MAX_PROBLEMS = 200


def _same_float(shown: Any, value: float) -> bool:
    """``shown`` (JSON) is ``value``: the same float64, or null for a non-finite value."""
    if not np.isfinite(value):
        return shown is None
    if isinstance(shown, bool) or not isinstance(shown, int | float):
        return False
    try:
        return float(shown) == value
    except OverflowError:
        return False


def _same_numbers(shown: Any, logged: np.ndarray) -> bool:
    """``shown`` (a JSON list) is ``logged`` flattened, each number its value in its dtype.

    Integers and booleans (as 0/1) must be the same integers; floats must convert to the very
    logged value of their dtype (the logger writes each float's shortest text; older logs the
    float64 ``repr``), non-finite ones shown as null.
    """
    flat = np.asarray(logged).reshape(-1)
    if not isinstance(shown, list) or len(shown) != flat.size:
        return False
    if flat.dtype.kind in "biu":
        return (shown == flat.astype(np.int64 if flat.dtype.kind == "b" else flat.dtype).tolist()
                and all(type(v) is int for v in shown))
    if all(type(v) is float or type(v) is int for v in shown):  # no null: all finite
        try:
            values = np.array(shown, np.float64)
        except OverflowError:
            return False
        with np.errstate(over="ignore", invalid="ignore"):
            return bool((values.astype(flat.dtype) == flat).all())
    if not all(v is None or type(v) is float or type(v) is int for v in shown):
        return False
    finite = np.isfinite(flat)
    if [v is None for v in shown] != (~finite).tolist():
        return False
    try:
        values = np.array([v for v in shown if v is not None], np.float64)
    except OverflowError:
        return False
    with np.errstate(over="ignore", invalid="ignore"):
        return bool((values.astype(flat.dtype) == flat[finite]).all())


def _fields(doc: Any, where: str, ints: tuple[str, ...], others: dict[str, tuple[type, ...]]
            ) -> dict[str, Any]:
    """``doc`` is an object with integer ``ints`` and ``others`` of their types (or refused)."""
    if not isinstance(doc, dict):
        raise McapFormatError(f"{where} is not a JSON object")
    for key in ints:
        if not is_int(doc.get(key)):
            raise McapFormatError(f"{where}: '{key}' = {str(doc.get(key))[:40]} is not an integer")
    for key, kinds in others.items():
        if key in doc and (isinstance(doc[key], bool) or not isinstance(doc[key], kinds)):
            raise McapFormatError(f"{where}: '{key}' = {str(doc[key])[:40]} has the wrong type")
    return doc


class _Timeline:
    """Learns the view's ``t0 + k * span + t * dt`` from its messages and checks each against it.

    ``dt`` is learnt from the first episode seen at two steps, each episode's start from its
    first message; :meth:`slots` checks at the end that the starts are one ``span`` apart.
    """

    def __init__(self) -> None:
        self.first: dict[int, tuple[int, int]] = {}  # episode -> (t, time) first seen
        self.dt: int | None = None

    def at(self, k: int, t: int, when: int) -> str | None:
        """A problem text if step ``t`` of episode ``k`` shown at ``when`` is off the timeline."""
        if k not in self.first:
            self.first[k] = (t, when)
            return None
        t0, when0 = self.first[k]
        if self.dt is None and t != t0:
            dt, rest = divmod(when - when0, t - t0)
            if rest or dt <= 0:
                return (f"shown at {when} ns and its step {t0} at {when0} ns: not equal positive "
                        "steps of time")
            self.dt = dt
            return None
        expected = when0 + (t - t0) * (self.dt or 0)
        if when != expected:
            return f"shown at {when} ns, where its episode's other steps put it at {expected} ns"
        return None

    def start(self, k: int) -> int | None:
        """Time of step 0 of episode ``k`` (None if it cannot be known)."""
        if k not in self.first:
            return None
        t0, when0 = self.first[k]
        if t0 and self.dt is None:
            return None
        return when0 - t0 * (self.dt or 0)

    def slots(self) -> tuple[list[str], tuple[int, int] | None]:
        """Problems with the episodes' starts, and ``(t0, span)`` when two episodes fix it."""
        starts = {k: s for k in sorted(self.first) if (s := self.start(k)) is not None}
        if len(starts) < 2:
            return [], None
        (k1, s1), (k2, s2) = list(starts.items())[:2]
        span, rest = divmod(s2 - s1, k2 - k1)
        if rest or span <= 0:
            return [f"episodes {k1} and {k2} start at {s1} and {s2} ns: not one slot of equal "
                    "positive length per episode"], None
        origin = s1 - k1 * span
        return [f"episode {k}: its steps are shown from {s} ns, not from {origin + k * span} ns "
                f"(episode {k1} starts at {s1} ns, one {span} ns slot per episode)"
                for k, s in starts.items() if s != origin + k * span], (origin, span)


class _View:
    """Pass 2: every view message checked against the log read in pass 1 (:meth:`visit`)."""

    def __init__(self, p: Path, log: LoggedRun):
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from mcap.records import Channel, Message

        self.p, self.log = p, log
        self._Channel, self._Message, self._Image = Channel, Message, CompressedImage
        self.legacy = "/episode/action" in log.topics
        self.channels: dict[int, str] = {}
        self.problems: list[str] = []
        self._flagged: set[tuple[str, Any]] = set()
        self._index: dict[int, dict[int, int] | None] = {}
        self._returns: dict[int, list[float]] = {}
        self.shown = {topic: {k: bytearray(len(s)) for k, s in log.steps.items()}
                      for topic in _STEP_TOPICS}
        self.timeline = _Timeline()
        self.logs: dict[tuple[int, str], int] = {}
        self.frames = array("q")

    # -- bookkeeping ------------------------------------------------------------------------

    def problem(self, topic: str, k: Any, text: str) -> None:
        """Record ``text`` unless ``topic`` already has a problem for episode ``k``."""
        key = (topic, k if k in self.log.steps or k in self.log.episodes else "other")
        if key not in self._flagged and len(self.problems) < _MAX_PROBLEMS:
            self._flagged.add(key)
            self.problems.append(text)

    def step(self, k: int, t: int) -> int | None:
        """Index of step ``t`` of episode ``k`` in ``log.steps[k]`` (None if not logged)."""
        steps = self.log.steps.get(k)
        if steps is None:
            return None
        if k not in self._index:  # steps are sorted by t; contiguous 0..n-1 is the usual case
            self._index[k] = (None if all(s["t"] == i for i, s in enumerate(steps))
                              else {s["t"]: i for i, s in enumerate(steps)})
        index = self._index[k]
        if index is None:
            return t if 0 <= t < len(steps) else None
        return index.get(t)

    def return_so_far(self, k: int, i: int) -> float:
        if k not in self._returns:  # float64 in step order, as the logger sums it
            self._returns[k] = list(accumulate(s["reward"] for s in self.log.steps[k]))
        return self._returns[k][i]

    def on_timeline(self, topic: str, k: int, t: int, message: Any, what: str) -> None:
        if message.publish_time != message.log_time:
            self.problem(topic, k, f"{what}: publish time {message.publish_time} ns is not its "
                                   f"log time {message.log_time} ns")
        off = self.timeline.at(k, t, message.log_time)
        if off:
            self.problem(topic, k, f"{what}: {off}")

    # -- records ----------------------------------------------------------------------------

    def visit(self, record: Any) -> None:
        """Dispatch one record of the second pass."""
        if isinstance(record, self._Channel):
            self.channels[record.id] = record.topic
            return
        if not isinstance(record, self._Message):
            return
        topic = self.channels.get(record.channel_id)
        if topic not in TOPICS:
            return
        where = f"{self.p}: {topic} message {record.sequence}"
        if topic == "/camera":
            self.frame(record, where)
            return
        try:
            doc = loads_json(record.data)
        except ValueError as exc:
            raise McapFormatError(f"{where} is not JSON ({str(exc)[:80]})") from None
        if topic == "/episode/log":
            self.log_entry(doc, record, where)
        else:
            self.step_view(topic, doc, record, where)

    def step_view(self, topic: str, doc: Any, message: Any, where: str) -> None:
        """One ``/episode/reward`` (or older ``/episode/action``/``observation``) message."""
        number = (int, float, type(None))
        if topic == "/episode/reward":
            doc = _fields(doc, where, ("episode", "t", "env"),
                          {"value": number, "return": number, "action": (list,),
                           "observation": (list,)})
            for key in ("value", "return"):
                if key not in doc:
                    raise McapFormatError(f"{where} lacks '{key}'")
        else:
            doc = _fields(doc, where, ("episode", "t"), {"values": (list,)})
            if "values" not in doc:
                raise McapFormatError(f"{where} lacks 'values'")
        k, t = doc["episode"], doc["t"]
        i = self.step(k, t)
        what = f"episode {k}, step {t}: {topic}"
        if i is None:
            self.problem(topic, k, f"{what} shows a step /steps does not hold")
            return
        shown = self.shown[topic][k]
        if shown[i]:
            self.problem(topic, k, f"{what} shows the step a second time")
        shown[i] = 1
        self.on_timeline(topic, k, t, message, what)
        s = self.log.steps[k][i]
        obs_shown = s["observation"].size <= MAX_OBSERVATION_VALUES
        extra = sorted(set(doc) - _KEYS[topic])
        diffs = [f"fields {str(extra)[:80]} the logger does not write"] if extra else []
        if topic == "/episode/reward":
            if not _same_float(doc["value"], s["reward"]):
                diffs.append(f"value {doc['value']!r}, the logged reward is {s['reward']!r}")
            ret = self.return_so_far(k, i)
            if not _same_float(doc["return"], ret):
                diffs.append(f"return {doc['return']!r}, the return so far is {ret!r}")
            if doc["env"] != s["env"]:
                diffs.append(f"env {doc['env']}, the step ran on env {s['env']}")
            if "action" in doc or not self.legacy:
                if not _same_numbers(doc.get("action"), s["action"]):
                    diffs.append(f"action {str(doc.get('action'))[:80]}, the logged action is "
                                 f"{str(s['action'].ravel().tolist())[:80]}")
            if "observation" in doc or (obs_shown and not self.legacy):
                if not _same_numbers(doc.get("observation"), s["observation"]):
                    diffs.append("an observation other than the logged one"
                                 if "observation" in doc else "no observation")
        else:
            logged = s["action"] if topic == "/episode/action" else s["observation"]
            if not _same_numbers(doc["values"], logged):
                diffs.append(f"values {str(doc['values'])[:80]}, the logged "
                             f"{topic.rsplit('/', 1)[1]} is {str(logged.ravel().tolist())[:80]}")
        if diffs:
            self.problem(topic, k, f"{what} shows {'; '.join(diffs)}")

    def log_entry(self, doc: Any, message: Any, where: str) -> None:
        """One ``/episode/log`` message: an episode's start or end, exactly as logged."""
        topic = "/episode/log"
        if not isinstance(doc, dict) or not isinstance(doc.get("message"), str):
            raise McapFormatError(f"{where} is not a foxglove.Log document with a message")
        match = _LOG_TEXT.match(doc["message"])
        if match is None:
            self.problem(topic, "other", f"{topic}: message {doc['message'][:80]!r} is not an "
                                         "episode's start or end (what the logger writes)")
            return
        k, kind = int(match[1]), match[2]
        steps, record = self.log.steps.get(k), self.log.episodes.get(k)
        if kind == "start":
            text, t = (f"episode {k} start (env {steps[0]['env']})", 0) if steps else (None, 0)
        else:
            how = "terminated" if record and record["terminated"] else "truncated"
            text, t = ((f"episode {k} end: return {record['return']:.6g}, {record['length']} "
                        f"steps, {how}", record["length"]) if record else (None, 0))
        what = f"episode {k}: /episode/log {kind}"
        if text is None:
            self.problem(topic, k, f"{what} for an episode with no "
                                   f"{'logged steps' if kind == 'start' else 'boundary record'}")
            return
        if (k, kind) in self.logs:
            self.problem(topic, k, f"{what} is shown a second time")
            return
        self.logs[k, kind] = message.log_time
        when = message.log_time
        expected = {"timestamp": {"sec": when // 1_000_000_000, "nsec": when % 1_000_000_000},
                    "level": 2, "message": text, "name": "jumpstart-eval", "file": "", "line": 0}
        if doc != expected:
            fields = sorted(k2 for k2 in set(doc) | set(expected) if doc.get(k2) != expected.get(k2))
            shown = {f: doc.get(f, "(absent)") for f in fields}
            self.problem(topic, k, f"{what} shows {str(shown)[:160]}; the log's records say "
                                   f"{str({f: expected.get(f, '(absent)') for f in fields})[:160]}")
        self.on_timeline(topic, k, t, message, what)

    def frame(self, message: Any, where: str) -> None:
        """One ``/camera`` frame: its time (which episode and step it shows) kept for the end."""
        if len(self.frames) >= self.log.frames:  # pass 1 counted them (bounded by MAX_FRAMES)
            raise McapFormatError(f"{self.p} changed while it was audited (more frames than "
                                  "its first read counted)")
        image = self._Image()
        try:
            image.ParseFromString(message.data)  # pass 1 parsed and checked it (same bytes)
        except Exception:  # noqa: BLE001 - DecodeError and kin: only if the file changed
            raise McapFormatError(f"{where} is not a foxglove.CompressedImage") from None
        stamp = image.timestamp.seconds * 1_000_000_000 + image.timestamp.nanos
        if stamp != message.log_time or message.publish_time != message.log_time:
            self.problem("/camera", "other", f"{where}: frame timestamp {stamp} ns, log time "
                                             f"{message.log_time} ns and publish time "
                                             f"{message.publish_time} ns differ")
        self.frames.append(message.log_time)

    # -- the end ----------------------------------------------------------------------------

    def finish(self) -> None:
        """Coverage of each channel, episode slots and the frames per episode."""
        log = self.log
        for topic in _STEP_TOPICS:
            if topic not in log.topics:
                continue
            for k, steps in sorted(log.steps.items()):
                wanted = len(steps) if topic != "/episode/observation" else (
                    len(steps) if steps[0]["observation"].size <= MAX_OBSERVATION_VALUES else 0)
                shown = sum(self.shown[topic][k])
                if shown != wanted:
                    self.problem(topic, k, f"episode {k}: {topic} shows {shown} of its "
                                           f"{wanted} logged steps")
        if "/episode/log" in log.topics:
            for k in sorted(log.steps):
                if (k, "start") not in self.logs:
                    self.problem("/episode/log", k, f"episode {k}: /episode/log shows no start")
            for k in sorted(log.episodes):
                if (k, "end") not in self.logs:
                    self.problem("/episode/log", k, f"episode {k}: /episode/log shows no end")
        slot_problems, slots = self.timeline.slots()
        self.problems += slot_problems
        if self.frames:
            self.check_frames(slots)

    def check_frames(self, slots: tuple[int, int] | None) -> None:
        """Each frame maps to (episode, step); the filmed episodes are 0..V-1, each complete."""
        log, dt = self.log, self.timeline.dt
        started = (set(log.steps) | set(log.episodes)
                   | set(log.result.get("discarded_episodes", [])))
        lengths = {k: len(log.steps.get(k, [])) for k in started}
        starts = {k: s for k in started
                  if (s := self.timeline.start(k)
                      if slots is None or k in self.timeline.first else slots[0] + k * slots[1])
                  is not None}
        seen: dict[int, bytearray] = {}
        for when in sorted(self.frames):
            if slots is not None:
                k = (when - slots[0]) // slots[1]
            else:  # one episode with a timeline: every frame must be one of its steps
                k = next(iter(starts), -1)
            j, rest = (divmod(when - starts[k], dt) if dt and k in starts
                       else ((0, when - starts[k]) if k in starts else (-1, 1)))
            if rest or not 0 <= j <= lengths.get(k, -1):
                self.problem("/camera", "other", f"/camera: a frame at {when} ns is at no step "
                                                 "of a logged episode")
                continue
            mine = seen.setdefault(k, bytearray(lengths[k] + 1))
            if mine[j]:
                self.problem("/camera", k, f"episode {k}: /camera shows frame {j} twice")
            mine[j] = 1
        filmed = sorted(seen)
        if filmed != list(range(len(filmed))):
            self.problem("/camera", "other", f"/camera films episodes {filmed[:10]}, not the "
                                             "first ones (what --video-episodes records)")
        for k in filmed:
            if sum(seen[k]) != lengths[k] + 1:
                self.problem("/camera", k, f"episode {k}: /camera shows {sum(seen[k])} frames; "
                                           f"its {lengths[k]} logged steps make "
                                           f"{lengths[k] + 1} (after reset and each step)")


def audit_view(path: str | Path, log: LoggedRun) -> list[str]:
    """Problems with the Foxglove view of the log at ``path`` (checks: the module docstring).

    Args:
        path: the log.
        log: what :func:`~eval_harness.mcap_read.read_log` read from it.

    Returns:
        One line per problem (the first per channel and episode, at most 200): empty when the
        view shows exactly the log's steps and records.

    Raises:
        McapFormatError: a view message that is not the JSON object its schema describes, or
            a file that changed between the two passes (their sha256 differ).
    """
    p = Path(path)
    problems = [f"channel {topic[:80]} is not one the logger writes (a viewer would show it "
                "unaudited)" for topic in log.topics if topic not in AUDITED_TOPICS]
    if not set(TOPICS) & set(log.topics):
        return problems  # a lite log: no view to check
    view = _View(p, log)
    digest = scan_log(p, view.visit)
    if log.sha256 is not None and digest != log.sha256:
        raise McapFormatError(f"{p} changed while it was audited (its bytes differ between the "
                              "two reads)")
    view.finish()
    return problems + view.problems
