"""The entry a fork server's children run in the sandbox tests (``sandbox_probes:main``).

:func:`main` takes ``[job folder]`` like :func:`jumpstart_site.worker.child.main`, reads
``probe.json`` from the folder (``{"probe": name, ...}``), runs that probe and returns its exit
status; what it saw goes to ``probe-out.json``. The tests start a
:class:`~jumpstart_site.worker.forkserver.ForkServer` with ``PYTHONPATH`` naming this folder.
"""

from __future__ import annotations

import json
import os
import resource
import socket
import time
from pathlib import Path


def _args(argv: list[str]) -> tuple[Path, dict]:
    folder = Path(argv[0])
    return folder, json.loads((folder / "probe.json").read_text())


def _out(folder: Path, doc: dict) -> None:
    (folder / "probe-out.json").write_text(json.dumps(doc))


def inspect(argv: list[str]) -> int:
    """What the child is confined by: rlimits, session, open descriptors, threads, parent."""
    folder, _ = _args(argv)
    fds = sorted(int(f) for f in os.listdir("/proc/self/fd"))
    _out(folder, {"pid": os.getpid(), "ppid": os.getppid(), "sid": os.getsid(0), "pgid": os.getpgid(0),
                  "as": resource.getrlimit(resource.RLIMIT_AS), "cpu": resource.getrlimit(resource.RLIMIT_CPU),
                  "core": resource.getrlimit(resource.RLIMIT_CORE),
                  "nofile": resource.getrlimit(resource.RLIMIT_NOFILE), "fds": fds,
                  "threads": len(os.listdir("/proc/self/task")), "cwd": os.getcwd(),
                  "torch_imported": "torch" in __import__("sys").modules})
    return 0


def network(argv: list[str]) -> int:
    """Exit 0 when a TCP connection to ``port`` on 127.0.0.1 succeeds, 7 when it cannot."""
    _, args = _args(argv)
    try:
        socket.create_connection(("127.0.0.1", args["port"]), timeout=2).close()
        return 0
    except OSError:
        return 7


def allocate(argv: list[str]) -> int:
    """Allocate and touch ``bytes`` bytes with numpy (imported before the fork).

    0, or 3 with the MemoryError recorded in ``error.json`` as the real child records its errors.
    """
    import numpy as np

    folder, args = _args(argv)
    try:
        block = np.ones(int(args["bytes"]), dtype=np.uint8)
        _out(folder, {"allocated": int(block.sum())})
        return 0
    except MemoryError as exc:
        (folder / "error.json").write_text(json.dumps({"type": "MemoryError", "message": str(exc)}))
        return 3


def sleep(argv: list[str]) -> int:
    """Write its pid, then sleep (for the wall clock, kills and a dying template)."""
    folder, args = _args(argv)
    _out(folder, {"pid": os.getpid()})
    time.sleep(float(args.get("seconds", 60)))
    return 0


PROBES = {"inspect": inspect, "network": network, "allocate": allocate, "sleep": sleep}


def main(argv: list[str]) -> int:
    """Run the probe ``probe.json`` names."""
    _, args = _args(argv)
    return PROBES[args["probe"]](argv)
