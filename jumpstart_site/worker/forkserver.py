"""A pre-imported template process that forks one fresh, sandboxed child per verification job.

Importing torch, d3rlpy, gymnasium, Minari and the harness takes seconds; a job's evaluation of a
small policy takes about as long. So each worker starts one *template* (:func:`serve` in a new
interpreter started with ``subprocess``: it never sees the worker's database connections,
threads or job data) that imports all of it
once (:func:`jumpstart_site.worker.child.preload`), then, for each job, forks a child that

1. closes every inherited descriptor but 0–2 (the protocol pipes included) and restores the
   default signal handlers;
2. is confined by :func:`~.sandbox.apply_sandbox` — new session, death with its parent, the
   ``RLIMIT_AS`` / ``RLIMIT_CPU`` / no-core / ``RLIMIT_NOFILE`` limits, a network namespace of
   its own where the kernel allows (recorded in the job folder) — *before* it touches the job;
3. only then opens the job folder (stderr to ``stderr.txt``, stdin and stdout ``/dev/null``),
   runs the entry (``jumpstart_site.worker.child:main``) on it and exits with its status.

One job per fresh child, one child at a time; nothing of a job survives in the template.
Fork safety: the template is single-threaded when it forks (the BLAS / OpenMP pools are held to
one thread and pyarrow's jemalloc background thread is switched off through the environment;
it counts its threads before every fork and refuses to fork with more than one), and it has not
run a torch operation. Its objects are frozen out of the garbage collector (``gc.freeze``), so
children copy few pages.

Protocol (JSON lines; the template's stdin and stdout, nothing else writes to them):
``{"ready": true, "vm_bytes", "import_s"}`` or ``{"ready": false, "error"}`` once; then per job
the worker sends ``{"folder", "limits"}``, the template answers ``{"pid"}`` after the fork (or
``{"error"}``), the worker may send ``{"kill": true}`` (the template kills the child's process
group before reaping it, so the pid cannot have been reused), and the template answers
``{"pid", "status"}`` (a ``waitpid`` status) once the child has ended. EOF on its stdin ends the
template; it also dies with its worker (``PR_SET_PDEATHSIG``) and so does a running child with it.

The wall clock and the heartbeat stay with the worker (:meth:`ForkServer.run`), as for a spawned
child (:func:`~.sandbox.run_sandboxed`); :class:`~.sandbox.Outcome` is the same either way.
"""

from __future__ import annotations

import gc
import importlib
import json
import os
import re
import select
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import JobError
from .sandbox import NETWORK_MARKER, Limits, Outcome, apply_sandbox, die_with_parent, stderr_tail

__all__ = ["ForkServer", "ForkServerError", "DEFAULT_ENTRY", "template_env"]

#: The function a child runs on its job folder (``module:function``, called with ``[folder]``).
DEFAULT_ENTRY = "jumpstart_site.worker.child:main"
_ENTRY_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
_LINE_MAX = 64 * 1024
_EXIT_SANDBOX_FAILED = 70
_KILL_GRACE_S = 10.0


class ForkServerError(JobError):
    """The template could not start, refused a fork, or died."""


def template_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` with what keeps the template single-threaded, and its output unbuffered.

    One BLAS / OpenMP thread, no jemalloc background thread in pyarrow.
    """
    out = dict(env)
    out.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                "JE_ARROW_MALLOC_CONF": "background_thread:false", "PYTHONUNBUFFERED": "1",
                "RUST_BACKTRACE": "0"})
    return out


# ------------------------------------------------------------------ the worker's side
class _Lines:
    """JSON lines from a pipe, with a timeout (bounded length; EOF raises)."""

    def __init__(self, fd: int):
        self.fd = fd
        self.buf = b""

    def read(self, timeout_s: float | None) -> dict[str, Any] | None:
        """The next message, or None when ``timeout_s`` passed first."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while b"\n" not in self.buf:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([self.fd], [], [], left)
            if not ready:
                return None
            chunk = os.read(self.fd, 65536)
            if not chunk:
                raise ForkServerError("the template process closed its pipe (it died)")
            self.buf += chunk
            if len(self.buf) > _LINE_MAX:
                raise ForkServerError("the template process sent an over-long message")
        line, self.buf = self.buf.split(b"\n", 1)
        msg = json.loads(line)
        if not isinstance(msg, dict):
            raise ForkServerError(f"the template process sent {line[:80]!r}")
        return msg


class ForkServer:
    """The worker's handle on its template process (see the module docstring).

    Args:
        env: the template's environment (its children inherit it); :func:`template_env` is
            applied.
        entry: ``module:function`` the children run on their job folder.
        start_timeout_s: how long the template may take to import everything.
    """

    def __init__(self, env: dict[str, str], entry: str = DEFAULT_ENTRY, start_timeout_s: float = 300.0):
        if not _ENTRY_RE.match(entry):
            raise ForkServerError(f"entry {entry!r} is not module:function")
        self.env = template_env(env)
        self.entry = entry
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None
        self.vm_bytes = 0
        self.import_s = 0.0
        self._lines: _Lines | None = None

    @property
    def alive(self) -> bool:
        """The template is running."""
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> None:
        """Start the template and wait until it has imported everything.

        Raises:
            ForkServerError: it exited, refused (e.g. not single-threaded) or timed out.
        """
        self.close()
        argv = [sys.executable, "-c", "import sys; from jumpstart_site.worker.forkserver import serve; "
                "sys.exit(serve(sys.argv[1]))", self.entry]
        self.proc = subprocess.Popen(argv,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=self.env,
                                     preexec_fn=die_with_parent, start_new_session=True, close_fds=True)
        assert self.proc.stdout is not None
        self._lines = _Lines(self.proc.stdout.fileno())
        try:
            hello = self._lines.read(self.start_timeout_s)
        except (ForkServerError, ValueError) as exc:
            self.close()
            raise ForkServerError(f"the template process failed to start: {exc}") from None
        if hello is None or not hello.get("ready"):
            why = "it took too long to import" if hello is None else str(hello.get("error", hello))[:500]
            self.close()
            raise ForkServerError(f"the template process failed to start: {why}")
        self.vm_bytes = int(hello.get("vm_bytes", 0))
        self.import_s = float(hello.get("import_s", 0.0))

    def close(self) -> None:
        """End the template (EOF, then SIGKILL if it lingers)."""
        proc, self.proc, self._lines = self.proc, None, None
        if proc is None:
            return
        try:
            if proc.stdin:
                proc.stdin.close()
            proc.wait(timeout=5)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        if proc.stdout:
            proc.stdout.close()

    def _send(self, msg: dict[str, Any]) -> None:
        assert self.proc is not None and self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps(msg).encode() + b"\n")
            self.proc.stdin.flush()
        except OSError as exc:
            raise ForkServerError(f"the template process is gone ({exc})") from None

    def run(self, folder: Path, limits: Limits, *, tick: Callable[[], bool] | None = None,
            tick_s: float = 2.0) -> Outcome:
        """Run the entry on ``folder`` in a fresh sandboxed child; like :func:`~.sandbox.run_sandboxed`.

        ``tick`` is called every ``tick_s`` while the child runs (False kills it); past
        ``limits.wall_s`` the child's process group is killed.

        Raises:
            ForkServerError: the template is not running, refused the fork, or died meanwhile
                (its child died with it); the caller may restart it.
        """
        if not self.alive or self._lines is None:
            raise ForkServerError("the template process is not running")
        marker = folder / NETWORK_MARKER
        marker.unlink(missing_ok=True)
        start = time.monotonic()
        self._send({"folder": str(folder), "limits": {
            "address_space_bytes": limits.address_space_bytes, "cpu_s": limits.cpu_s,
            "max_files": limits.max_files, "isolate_network": limits.isolate_network}})
        forked = self._lines.read(60.0)
        if forked is None or "pid" not in forked:
            why = "no answer" if forked is None else str(forked.get("error", forked))[:500]
            raise ForkServerError(f"the template process did not fork: {why}")
        timed_out = killed = False
        kill_at = None
        while True:
            msg = self._lines.read(tick_s)
            if msg is not None:
                if msg.get("pid") == forked["pid"] and isinstance(msg.get("status"), int):
                    status = msg["status"]
                    break
                raise ForkServerError(f"the template process sent {str(msg)[:200]}")
            if not killed and time.monotonic() - start > limits.wall_s:
                timed_out = killed = True
            elif not killed and tick is not None and not tick():
                killed = True
            if killed and kill_at is None:
                kill_at = time.monotonic()
                self._send({"kill": True})
            elif kill_at is not None and time.monotonic() - kill_at > _KILL_GRACE_S:
                self.close()  # its child dies with it
                raise ForkServerError("the template process did not reap a killed child")
        return Outcome(os.waitstatus_to_exitcode(status), timed_out, stderr_tail(folder / "stderr.txt"),
                       marker.exists(), time.monotonic() - start)


# ------------------------------------------------------------------ the template's side
def _threads() -> int:
    return len(os.listdir("/proc/self/task"))


def _vm_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def _limits(doc: Any) -> Limits:
    if not isinstance(doc, dict):
        raise ValueError("limits is not an object")
    ints = {k: doc.get(k) for k in ("address_space_bytes", "cpu_s", "max_files")}
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in ints.values()):
        raise ValueError(f"limits {ints} are not positive integers")
    if not isinstance(doc.get("isolate_network"), bool):
        raise ValueError("limits.isolate_network is not a boolean")
    return Limits(address_space_bytes=ints["address_space_bytes"], cpu_s=ints["cpu_s"],  # type: ignore[arg-type]
                  max_files=ints["max_files"], isolate_network=doc["isolate_network"])  # type: ignore[arg-type]


def _child(entry: Callable[[list[str]], int], parent: int, folder: Path, limits: Limits) -> None:
    """In the forked child: confine, then run the job; never returns."""
    try:
        os.closerange(3, max(os.sysconf("SC_OPEN_MAX"), 1024))  # the protocol pipes included
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGCHLD):
            signal.signal(sig, signal.SIG_DFL)
        apply_sandbox(limits, folder / NETWORK_MARKER)
        if os.getppid() != parent:  # the template died before the death signal was armed
            os._exit(_EXIT_SANDBOX_FAILED)
        null = os.open(os.devnull, os.O_RDWR)
        err = os.open(folder / "stderr.txt", os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
        os.dup2(null, 0)
        os.dup2(null, 1)
        os.dup2(err, 2)
        os.close(null)
        os.close(err)
        os.chdir(folder)
    except BaseException:  # noqa: BLE001 - never run a job unconfined
        os._exit(_EXIT_SANDBOX_FAILED)
    try:
        code = int(entry([str(folder)]))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - the child reports and exits, whatever happened
        traceback.print_exc()
        code = 1
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)  # skip interpreter teardown: nothing of the template's state is finalized


def _reap(pid: int, inbox: _Lines) -> int:
    """Wait for ``pid`` while answering kill requests; its waitpid status."""
    try:
        pidfd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        pidfd = None
    try:
        while True:
            fds = [inbox.fd] + ([pidfd] if pidfd is not None else [])
            ready, _, _ = select.select(fds, [], [], None if pidfd is not None else 0.05)
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                return status
            if inbox.fd in ready:
                try:
                    msg = inbox.read(0)
                except ForkServerError:  # the worker is gone: so is the job
                    msg = {"kill": True, "eof": True}
                if msg is not None and msg.get("kill"):
                    try:
                        os.killpg(pid, signal.SIGKILL)  # not reaped yet: the group is still the child's
                    except ProcessLookupError:
                        pass
                    if msg.get("eof"):
                        os.waitpid(pid, 0)
                        os._exit(0)
    finally:
        if pidfd is not None:
            os.close(pidfd)


def serve(entry_name: str) -> int:
    """The template's main loop (run by :meth:`ForkServer.start` in a new interpreter); its exit status."""
    out = os.dup(1)
    os.dup2(2, 1)  # stray prints go to stderr, never into the protocol
    inbox = _Lines(os.dup(0))
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)  # the worker ends it (EOF), or its death does

    def send(msg: dict[str, Any]) -> None:
        os.write(out, json.dumps(msg).encode() + b"\n")

    t0 = time.perf_counter()
    try:
        if not _ENTRY_RE.match(entry_name):
            raise ValueError(f"entry {entry_name!r} is not module:function")
        module, _, func = entry_name.partition(":")
        from .child import preload

        preload()
        entry = getattr(importlib.import_module(module), func)
        gc.collect()
        gc.freeze()
        if _threads() != 1:
            raise RuntimeError(f"the template has {_threads()} threads after its imports; it forks only "
                               "when single-threaded")
    except Exception as exc:  # noqa: BLE001 - reported to the worker, which falls back
        send({"ready": False, "error": f"{type(exc).__name__}: {' '.join(str(exc).split())[:400]}"})
        return 1
    template = os.getpid()
    send({"ready": True, "vm_bytes": _vm_bytes(), "import_s": round(time.perf_counter() - t0, 3),
          "pid": template})
    while True:
        try:
            msg = inbox.read(None)
        except ForkServerError:
            return 0  # EOF: the worker closed it
        if msg.get("kill"):  # for a child already reaped (it ended as the worker gave up on it)
            continue
        try:
            folder = Path(str(msg.get("folder", "")))
            if not folder.is_absolute() or not folder.is_dir() or folder.is_symlink():
                raise ValueError(f"folder {str(folder)[:200]!r} is not an existing absolute folder")
            limits = _limits(msg.get("limits"))
            if _threads() != 1:
                raise RuntimeError(f"the template has {_threads()} threads; it forks only when "
                                   "single-threaded")
        except (ValueError, RuntimeError) as exc:
            send({"error": str(exc)})
            continue
        pid = os.fork()
        if pid == 0:
            _child(entry, template, folder, limits)
        send({"pid": pid})
        send({"pid": pid, "status": _reap(pid, inbox)})
