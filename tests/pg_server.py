"""A real PostgreSQL server for the tests: one throwaway cluster per session, one database per test.

The site's store must work on PostgreSQL (``--db postgresql+psycopg://...``) as well as on
SQLite, and no mock tells us that it does. So this plugin (registered from ``conftest.py``)
runs Debian's own server binaries:

* :func:`postgres_server` (session): ``initdb`` a cluster in a fresh temporary folder and start
  it with ``pg_ctl``, listening on ``127.0.0.1`` on a free port (its Unix socket in that folder,
  never ``/var/run/postgresql``), ``trust`` authentication for loopback and the socket only,
  and ``fsync``/``synchronous_commit``/``full_page_writes`` off (a test cluster need not
  survive a crash). At session end it is stopped (``pg_ctl stop -m fast``) and its folder
  removed, whether the tests passed or not. A small watchdog process holds a pipe from pytest
  and does the same when that pipe closes, so a pytest killed outright (SIGTERM from a
  ``timeout``, SIGKILL), whose fixtures never tear down, leaves no server running either.
* :func:`postgres_url` (function): ``CREATE DATABASE`` of a fresh, empty database and its
  SQLAlchemy URL ``postgresql+psycopg://postgres@127.0.0.1:<port>/<db>``; it is dropped
  (``WITH (FORCE)``, closing connections a test left open) after the test. A database costs
  milliseconds, the server a second or two, hence the split.

Why ``runuser``: the tests run as root (CI and the developers' machines), and PostgreSQL
refuses to run as root. When the effective uid is 0, ``initdb`` and ``pg_ctl`` run as the
unprivileged ``postgres`` user (created by Debian's ``postgresql`` package) through
``runuser -u postgres --``, in a folder chowned to it; the folder is made under a temporary
directory every ancestor of which that user can traverse (pytest's own ``/tmp/pytest-of-root``
is private to root). Run as any other user, the binaries run directly.

The binaries are the newest ``/usr/lib/postgresql/<version>/bin`` or ``pg_config --bindir``;
``scripts/system_packages.sh`` (run by ``make test``) installs the package when it is missing.
Without them the fixtures fail, naming that script: a skipped store test would hide a broken
deployment path.
"""

from __future__ import annotations

import contextlib
import glob
import itertools
import os
import pwd
import re
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

__all__ = ["PostgresServer", "find_bindir", "postgres_server", "postgres_url"]

PG_USER = "postgres"  # the OS user the server runs as under root, and the database superuser
_START_TIMEOUT_S = 60
_db_numbers = itertools.count(1)


def find_bindir() -> Path | None:
    """The folder of ``initdb``/``pg_ctl``: the newest ``/usr/lib/postgresql/*/bin``, else ``pg_config``'s."""
    def version(path: str) -> tuple[int, ...]:
        return tuple(int(p) for p in re.findall(r"\d+", Path(path).parent.parent.name))

    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=version)
    if found:
        return Path(found[-1]).parent
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        out = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True, timeout=10, check=True)
        bindir = Path(out.stdout.strip())
        if (bindir / "initdb").exists() and (bindir / "pg_ctl").exists():
            return bindir
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _traversable_by_others(path: Path) -> bool:
    return all(p.stat().st_mode & stat.S_IXOTH for p in (path, *path.parents))


def _base_dir() -> Path:
    """A fresh folder the server's user can own and reach (chowned to it when we are root)."""
    candidates = [Path(tempfile.gettempdir()).resolve(), Path("/tmp"), Path("/dev/shm")]
    parent = next((c for c in candidates if c.is_dir() and _traversable_by_others(c)), candidates[0])
    base = Path(tempfile.mkdtemp(prefix="jumpstart-pg-", dir=parent))
    if os.geteuid() == 0:
        user = pwd.getpwnam(PG_USER)
        os.chown(base, user.pw_uid, user.pw_gid)
    return base


@dataclass
class PostgresServer:
    """A running throwaway cluster: where it listens and how to stop it."""

    bindir: Path
    base: Path
    host: str
    port: int
    user: str = PG_USER

    @property
    def datadir(self) -> Path:
        return self.base / "data"

    @property
    def logfile(self) -> Path:
        return self.base / "server.log"

    def url(self, database: str = "postgres") -> str:
        """The SQLAlchemy URL of ``database`` on this server (no password: trust auth)."""
        return f"postgresql+psycopg://{self.user}@{self.host}:{self.port}/{database}"

    def command(self, binary: str, *args: str) -> list[str]:
        """The command line of one of the server's binaries: through ``runuser`` when we are root."""
        cmd = [str(self.bindir / binary), *args]
        return ["runuser", "-u", PG_USER, "--", *cmd] if os.geteuid() == 0 else cmd

    def run(self, binary: str, *args: str, timeout: float = _START_TIMEOUT_S) -> subprocess.CompletedProcess:
        """Run one of the server's binaries (as ``postgres`` when we are root); output captured."""
        cmd = self.command(binary, *args)
        env = {k: v for k, v in os.environ.items() if not k.startswith("PG")}
        # cwd: the server's user may not be able to read the checkout (CI clones into a 0700 folder)
        return subprocess.run(cmd, cwd=self.base, env=env, capture_output=True, text=True, timeout=timeout)

    def _check(self, proc: subprocess.CompletedProcess, what: str) -> None:
        if proc.returncode != 0:
            log = self.logfile.read_text(errors="replace")[-2000:] if self.logfile.exists() else ""
            raise RuntimeError(f"PostgreSQL {what} failed (exit {proc.returncode}):\n{proc.stdout}\n"
                               f"{proc.stderr}\n{log}")

    def init(self) -> None:
        """``initdb`` the cluster and write its configuration (loopback only, trust, no fsync)."""
        self._check(self.run("initdb", "-D", str(self.datadir), "-U", self.user, "--auth=trust",
                             "--encoding=UTF8", "--no-locale", "--no-sync", "--no-instructions"),
                    "initdb")
        # overwriting keeps the files' owner; only loopback TCP and our own socket are trusted
        (self.datadir / "pg_hba.conf").write_text(
            "local all all trust\nhost all all 127.0.0.1/32 trust\n")
        with open(self.datadir / "postgresql.conf", "a") as conf:
            conf.write(f"\n# jumpstart tests\nlisten_addresses = '{self.host}'\nport = {self.port}\n"
                       f"unix_socket_directories = '{self.base}'\nfsync = off\n"
                       "synchronous_commit = off\nfull_page_writes = off\nmax_connections = 200\n"
                       "timezone = 'UTC'\n")

    def start(self) -> None:
        self._check(self.run("pg_ctl", "-D", str(self.datadir), "-l", str(self.logfile), "-w",
                             "-t", str(_START_TIMEOUT_S), "start"), "start")

    def running(self) -> bool:
        return self.datadir.exists() and self.run("pg_ctl", "-D", str(self.datadir), "status").returncode == 0

    def _stop_args(self, mode: str = "fast") -> tuple[str, ...]:
        return ("pg_ctl", "-D", str(self.datadir), "-m", mode, "-w", "-t", "30", "stop")

    def watchdog(self) -> subprocess.Popen:
        """A process that stops the server and removes its folder once pytest's end of a pipe closes."""
        code = ("import os, shutil, subprocess, sys\n"
                "sys.stdin.buffer.read()\n"  # EOF: pytest closed it, exited or was killed
                "if os.path.isdir(sys.argv[1]):\n"
                "    subprocess.run(sys.argv[3:], cwd=sys.argv[2], stdout=subprocess.DEVNULL,"
                " stderr=subprocess.DEVNULL)\n"
                "shutil.rmtree(sys.argv[2], ignore_errors=True)\n")
        cmd = [sys.executable, "-c", code, str(self.datadir), str(self.base), *self.command(*self._stop_args())]
        return subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)  # a Ctrl-C to pytest's group must not end it first

    def stop(self) -> None:
        """Stop the server (fast: rolls back open transactions), then remove its folder; idempotent."""
        if self.running():
            proc = self.run(*self._stop_args())
            if proc.returncode != 0:  # last resort: nothing may be left running
                self.run(*self._stop_args("immediate"))
        if not self.running():  # a server that would not stop keeps its folder (and its watchdog)
            shutil.rmtree(self.base, ignore_errors=True)

    def admin(self):  # noqa: ANN201 - psycopg.Connection, imported lazily
        """An autocommit connection to the maintenance database (for CREATE/DROP DATABASE)."""
        import psycopg

        return psycopg.connect(host=self.host, port=self.port, user=self.user, dbname="postgres",
                               autocommit=True, connect_timeout=10)


def start_server() -> tuple[PostgresServer, subprocess.Popen]:
    """Init and start a fresh cluster (retrying on another port if the free one was taken).

    Returns the server and its watchdog, started first, so that no moment exists when a killed
    pytest would leave a server behind; hand both to :func:`release`.
    """
    bindir = find_bindir()
    if bindir is None:
        pytest.fail("no PostgreSQL server binaries (/usr/lib/postgresql/*/bin/initdb); "
                    "run `bash scripts/system_packages.sh` (Debian package postgresql)", pytrace=False)
    if os.geteuid() == 0:
        try:
            pwd.getpwnam(PG_USER)
        except KeyError:
            pytest.fail(f"running as root but there is no {PG_USER!r} user to run PostgreSQL as "
                        "(Debian's postgresql package creates it)", pytrace=False)
    for attempt in range(3):
        server = PostgresServer(bindir=bindir, base=_base_dir(), host="127.0.0.1", port=_free_port())
        guard = server.watchdog()
        try:
            server.init()
            server.start()
            return server, guard
        except BaseException as exc:
            release(server, guard)
            if attempt == 2 or not isinstance(exc, RuntimeError | subprocess.TimeoutExpired):
                raise
    raise AssertionError("unreachable")


def release(server: PostgresServer, guard: subprocess.Popen) -> None:
    """Stop the server; then its watchdog is not needed (if stopping failed, it tries once we exit)."""
    try:
        server.stop()
    finally:
        if not server.base.exists():
            guard.kill()
            guard.wait()
        guard.stdin.close()


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """A PostgreSQL server for the whole session, stopped at its end whatever the outcome."""
    server, guard = start_server()
    try:
        yield server
    finally:
        release(server, guard)


@pytest.fixture
def postgres_url(postgres_server: PostgresServer) -> Iterator[str]:
    """A fresh, empty database for this test; its SQLAlchemy URL (``postgresql+psycopg://...``)."""
    name = f"jz_test_{next(_db_numbers)}"
    with postgres_server.admin() as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    yield postgres_server.url(name)
    with postgres_server.admin() as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
