"""``jumpstart-zoo serve`` starts a real server process that serves pages and JSON."""

import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
from conftest import stop_process

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_starts_a_server_on_a_free_port(tmp_path):
    port = _free_port()
    db = tmp_path / "store" / "site.db"
    env = {**os.environ, "JUMPSTART_ZOO_HOME": str(tmp_path / "home")}
    proc = subprocess.Popen([EXE, "serve", "--zoo", str(tmp_path / "zoo"), "--db", f"sqlite:///{db}",
                             "--host", "127.0.0.1", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                home = httpx.get(base + "/", timeout=5)
                break
            except httpx.TransportError:
                assert proc.poll() is None, proc.communicate()[1].decode()
                assert time.monotonic() < deadline, "the server did not start within 60 s"
                time.sleep(0.2)
        assert home.status_code == 200 and "JumpStart Zoo" in home.text
        api = httpx.get(base + "/api/home", timeout=5).json()
        assert api["counts"]["policies"] == 0 and api["leaderboard"] == []
        assert httpx.get(base + "/api/search?algorithm=nope", timeout=5).status_code == 422
        assert db.is_file()  # the store was created and migrated at start
    finally:
        stop_process(proc)


def test_serve_refuses_a_bad_database_url_in_one_line(tmp_path):
    r = subprocess.run([EXE, "serve", "--zoo", str(tmp_path / "zoo"), "--db", "not a url"],
                       capture_output=True, text=True, timeout=120,
                       env={**os.environ, "JUMPSTART_ZOO_HOME": str(tmp_path / "home")})
    assert r.returncode == 2 and "site database" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_nothing_imports_the_site():
    root = Path(__file__).resolve().parents[1]
    hits = [str(p.relative_to(root)) for pkg in ("jumpstart_zoo", "eval_harness")
            for p in (root / pkg).rglob("*.py")
            if re.search(r"^\s*(from|import)\s+jumpstart_site", p.read_text(encoding="utf-8"), re.M)]
    assert hits == []
    out = subprocess.run([sys.executable, "-c", "import sys, jumpstart_zoo.cli, eval_harness; "
                          "print(sorted(m for m in sys.modules if m.startswith('jumpstart_site')) == "
                          "['jumpstart_site', 'jumpstart_site.cli'], 'fastapi' in sys.modules)"],
                         capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["True", "False"], out.stderr  # serve registers; fastapi loads on use
