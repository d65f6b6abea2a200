"""Run a command in a child process with resource limits and, where the kernel allows, no network.

Limits (:class:`Limits`), applied in the child between ``fork`` and ``exec`` (:func:`run_sandboxed`)
or, for a child forked from the pre-imported template (:mod:`.forkserver`), right after ``fork``
and before it touches the job (:func:`apply_sandbox`):

- ``RLIMIT_AS``: the child's whole address space in bytes, its libraries included (a config that
  asks for a huge module fails to allocate). A forked child inherits the template's mappings
  (torch, d3rlpy, MuJoCo: about 1.4 GiB of address space here), so the limit bounds those plus
  whatever the evaluation maps; a spawned child maps the same libraries itself;
- ``RLIMIT_CPU``: CPU seconds (the kernel sends SIGXCPU, then SIGKILL);
- ``RLIMIT_CORE`` 0 (no core dumps), ``RLIMIT_NOFILE``;
- a wall clock enforced by the parent: past it the child's whole process group is killed;
- the child dies with its worker (``PR_SET_PDEATHSIG``): a killed worker leaves nothing running.

Network: the child calls ``unshare(CLONE_NEWNET)`` (a new network namespace holding only a down
loopback device) and ``unshare(CLONE_NEWUSER)`` first when not root. Where the kernel refuses
(no user namespaces, a seccomp profile), the child still runs and :class:`Outcome` says
``network_isolated=False`` so the result records it: the evaluation needs no network either way.
"""

from __future__ import annotations

import ctypes
import os
import resource
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Limits", "Outcome", "run_sandboxed", "die_with_parent", "apply_sandbox", "exit_reason",
           "stderr_tail", "NETWORK_MARKER"]

_CLONE_NEWUSER = 0x10000000
_CLONE_NEWNET = 0x40000000
_PR_SET_PDEATHSIG = 1
#: The file a sandboxed child creates in its job folder once its network namespace is its own.
NETWORK_MARKER = ".network-isolated"


def die_with_parent() -> None:
    """In a child (pre-exec): the kernel sends it SIGKILL when its parent dies (Linux)."""
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


@dataclass(frozen=True)
class Limits:
    """Resource limits of one sandboxed child.

    Attributes:
        address_space_bytes: RLIMIT_AS (default 8 GiB: torch and MuJoCo map a lot).
        cpu_s: RLIMIT_CPU seconds.
        wall_s: wall-clock seconds before the parent kills the child.
        max_files: RLIMIT_NOFILE.
        isolate_network: try a new network namespace.
    """

    address_space_bytes: int = 8 * 2**30
    cpu_s: int = 1800
    wall_s: float = 1800.0
    max_files: int = 1024
    isolate_network: bool = True


@dataclass(frozen=True)
class Outcome:
    """How the child ended: exit code (negative: killed by that signal), why, its stderr tail."""

    returncode: int
    timed_out: bool
    stderr_tail: str
    network_isolated: bool
    wall_s: float

    @property
    def reason(self) -> str:
        """One line saying how the child ended."""
        if self.timed_out:
            return f"killed after the wall-clock limit ({self.wall_s:.0f} s)"
        if self.returncode == -signal.SIGXCPU or self.returncode == -signal.SIGKILL:
            return f"killed by signal {signal.Signals(-self.returncode).name} (CPU-time or memory limit)"
        return exit_reason(self.returncode)


def exit_reason(returncode: int) -> str:
    """``killed by signal SIGKILL`` / ``exited with status 3`` for a ``Popen.returncode``."""
    if returncode < 0:
        try:
            return f"killed by signal {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with status {returncode}"


def apply_sandbox(limits: Limits, marker: Path | None) -> None:
    """Confine the calling process (a fresh child, single-threaded, before it touches the job).

    A new session (the parent kills the whole group), death with the parent, the rlimits of
    ``limits`` and, when asked, a new network namespace; on success the empty ``marker`` file is
    created (the parent reads it: the kernel may refuse the namespace). ``RLIMIT_AS`` is absolute:
    what the process already maps counts against it.
    """
    os.setsid()
    die_with_parent()  # a killed worker (or template) leaves no evaluation running
    resource.setrlimit(resource.RLIMIT_AS, (limits.address_space_bytes, limits.address_space_bytes))
    resource.setrlimit(resource.RLIMIT_CPU, (limits.cpu_s, limits.cpu_s + 5))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    resource.setrlimit(resource.RLIMIT_NOFILE, (limits.max_files, limits.max_files))
    if limits.isolate_network:
        libc = ctypes.CDLL(None, use_errno=True)
        flags = _CLONE_NEWNET if os.geteuid() == 0 else (_CLONE_NEWUSER | _CLONE_NEWNET)
        if libc.unshare(flags) == 0 and marker is not None:
            fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            os.close(fd)


def _preexec(limits: Limits, marker: Path) -> Callable[[], None]:
    def hook() -> None:  # runs in the child after fork, before exec
        apply_sandbox(limits, marker)
    return hook


def run_sandboxed(argv: Sequence[str], limits: Limits, *, cwd: Path, env: dict[str, str],
                  tick: Callable[[], bool] | None = None, tick_s: float = 2.0) -> Outcome:
    """Run ``argv`` under ``limits``; call ``tick`` every ``tick_s`` while it runs.

    Args:
        argv: the command (the worker passes ``python -m jumpstart_site.worker.child <dir>``).
        limits: resource limits.
        cwd: its working folder (the job folder; stderr goes to ``cwd/stderr.txt``).
        env: its whole environment.
        tick: called periodically (the heartbeat); returning False kills the child (the job was
            taken from this worker).
        tick_s: seconds between calls of ``tick``.

    Returns:
        The outcome; the caller reads the child's result file from ``cwd``.
    """
    marker = cwd / NETWORK_MARKER
    marker.unlink(missing_ok=True)
    err_path = cwd / "stderr.txt"
    start = time.monotonic()
    timed_out = False
    with err_path.open("wb") as err:
        proc = subprocess.Popen(list(argv), cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=_preexec(limits, marker), close_fds=True)
        try:
            while True:
                try:
                    proc.wait(timeout=tick_s)
                    break
                except subprocess.TimeoutExpired:
                    pass
                if time.monotonic() - start > limits.wall_s:
                    timed_out = True
                    _kill_group(proc)
                    break
                if tick is not None and not tick():
                    _kill_group(proc)
                    break
        except BaseException:
            _kill_group(proc)
            raise
    return Outcome(proc.returncode, timed_out, stderr_tail(err_path), marker.exists(),
                   time.monotonic() - start)


def stderr_tail(path: Path, limit: int = 4000) -> str:
    """The last ``limit`` bytes of a child's stderr file, decoded ('' when it is missing)."""
    try:
        with path.open("rb") as f:
            f.seek(max(0, os.fstat(f.fileno()).st_size - limit))
            return f.read(limit).decode("utf-8", "replace")
    except OSError:
        return ""


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.wait()
