"""Supervised workers: restarts with back-off, health in the store, /api/workers, and collected
job folders — down to a real ``serve --workers 1`` whose worker is SIGKILLed mid-job."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from conftest import CONTINUOUS, TINY, reweighted_run

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


def _wait(what, timeout: float = 120.0, every: float = 0.1):  # noqa: ANN001, ANN202 - a predicate
    deadline = time.monotonic() + timeout
    while True:
        got = what()
        if got:
            return got
        assert time.monotonic() < deadline, f"timed out waiting for {what.__doc__ or what}"
        time.sleep(every)


@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'q.db'}"
    return request.getfixturevalue("postgres_url")


def _job_for(engine, n: int = 1) -> list[int]:
    from sqlalchemy.orm import Session

    from jumpstart_site.store.models import Job, Submission

    with Session(engine) as s, s.begin():
        sub = Submission(algorithm="bc", dataset=CONTINUOUS, model_sha256=os.urandom(32).hex(), model_size=1,
                         config_sha256="b" * 64, provenance_sha256="c" * 64)
        s.add(sub)
        s.flush()
        jobs = [Job(submission_id=sub.id, protocol_id="p-x") for _ in range(n)]
        s.add_all(jobs)
        s.flush()
        return [j.id for j in jobs]


def _row(engine, worker_id: str) -> dict:
    from sqlalchemy.orm import Session

    from jumpstart_site.worker import health

    with Session(engine) as s:
        return next(w for w in health.workers(s) if w["id"] == worker_id)


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        parent = todo.pop()
        for p in Path("/proc").iterdir():
            try:
                if p.name.isdigit() and int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == parent:
                    out.append(int(p.name))
                    todo.append(int(p.name))
            except OSError:
                continue
    return out


def _running(pid: int) -> bool:
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


# ----------------------------------------------------------------- the back-off itself
def test_backoff_doubles_up_to_its_cap_and_starts_afresh_after_a_stable_run():
    from jumpstart_site.worker.supervisor import Backoff

    b = Backoff(initial_s=1.0, cap_s=8.0, stable_s=60.0, crash_after=3)
    quick, seen = 0, []
    for _ in range(6):  # each death 2 s after its start: quick
        quick, delay, crashing = b.on_exit(2.0, quick)
        seen.append((delay, crashing))
    assert seen == [(1.0, False), (2.0, False), (4.0, True), (8.0, True), (8.0, True), (8.0, True)]
    quick, delay, crashing = b.on_exit(61.0, quick)  # it stayed up: the count starts afresh
    assert (quick, delay, crashing) == (1, 1.0, False)


def _python(code: str):  # noqa: ANN202 - the supervisor's argv factory
    return lambda worker_id: [sys.executable, "-c", code, worker_id]


def test_a_worker_that_dies_at_start_is_reported_crashing_and_not_restarted_in_a_hot_loop(store_url, tmp_path):
    """A real process that exits at once: delays 0.2, 0.4, 0.8, 0.8…; ``crashing`` from the 3rd."""
    from jumpstart_site.store import open_store
    from jumpstart_site.worker.supervisor import Backoff, Supervisor

    engine = open_store(store_url)
    lines: list[str] = []
    sup = Supervisor(engine, _python("import sys; sys.exit(3)"), 1, data_dir=tmp_path,
                     backoff=Backoff(initial_s=0.2, cap_s=0.8, stable_s=30.0, crash_after=3), log=lines.append)
    slot = sup.slots[0]
    t0 = time.monotonic()
    sup.start()
    try:
        _wait(lambda: len(slot.history) >= 5, timeout=60)
    finally:
        sup.stop()
    elapsed = time.monotonic() - t0
    delays = [d for _, d in slot.history]
    assert delays[:5] == [0.2, 0.4, 0.8, 0.8, 0.8], slot.history
    assert sum(delays[:-1]) <= elapsed, "each restart waited its delay"
    assert all(how.startswith("exited with status 3") for how, _ in slot.history)
    assert sum("died 3 times within" in ln for ln in lines) == 1, lines  # reported once, not per death
    row = _row(engine, slot.worker_id)
    assert row["restarts"] == len(slot.history) and row["last_exit"].startswith("exited with status 3")
    assert row["state"] in ("crashing", "stopped") and not row["alive"]
    engine.dispose()


def test_a_worker_that_stayed_up_is_restarted_after_the_first_delay_again(tmp_path):
    from jumpstart_site.store import open_store
    from jumpstart_site.worker.supervisor import Backoff, Supervisor

    engine = open_store(f"sqlite:///{tmp_path / 's.db'}")
    sup = Supervisor(engine, _python("import sys, time; time.sleep(0.5); sys.exit(1)"), 1, data_dir=tmp_path,
                     backoff=Backoff(initial_s=0.1, cap_s=5.0, stable_s=0.3, crash_after=2), log=lambda _: None)
    slot = sup.slots[0]
    sup.start()
    try:
        _wait(lambda: len(slot.history) >= 3, timeout=60)
        assert _row(engine, slot.worker_id)["state"] in ("restarting", "starting")
    finally:
        sup.stop()
    assert [d for _, d in slot.history[:3]] == [0.1, 0.1, 0.1]
    engine.dispose()


def test_a_dead_workers_job_is_requeued_at_once_and_its_folder_removed(store_url, tmp_path):
    """The supervisor sees its process die: the job it held goes back to PENDING without waiting
    for the heartbeat timeout, the dead attempt's folder goes, a later attempt's stays."""
    from jumpstart_site import queue
    from jumpstart_site.store import open_store
    from jumpstart_site.store.models import Job
    from jumpstart_site.worker.supervisor import Backoff, Supervisor

    engine = open_store(store_url)
    (job_id,) = _job_for(engine)
    sup = Supervisor(engine, _python("import time; time.sleep(600)"), 1, data_dir=tmp_path, stale_s=3600,
                     backoff=Backoff(initial_s=0.2), log=lambda _: None)
    slot = sup.slots[0]
    sup.start()
    try:
        pid = _wait(lambda: sup.pids()[0])
        claimed = queue.claim(engine, slot.worker_id)
        assert claimed is not None and claimed.job_id == job_id
        dead = tmp_path / "jobs" / f"{job_id}-1-abcdef"
        (dead / "run").mkdir(parents=True)
        later = tmp_path / "jobs" / f"{job_id}-2-abcdef"
        later.mkdir()
        other = tmp_path / "jobs" / "notes.txt"
        other.write_text("not a job folder")
        os.kill(pid, signal.SIGKILL)
        from sqlalchemy.orm import Session

        def requeued() -> bool:
            with Session(engine) as s:
                return s.get(Job, job_id).state == "PENDING"

        _wait(requeued, timeout=30)
        assert not dead.exists() and later.exists() and other.exists()
        row = _wait(lambda: (r := _row(engine, slot.worker_id))["restarts"] == 1 and r, timeout=30)
        assert row["last_exit"].startswith("killed by signal SIGKILL")
        with Session(engine) as s:
            assert "SIGKILL" in s.get(Job, job_id).reason
        _wait(lambda: sup.pids()[0] not in (None, pid), timeout=30)  # started again
    finally:
        sup.stop()
    assert _row(engine, slot.worker_id)["state"] == "stopped"
    engine.dispose()


def test_abandoned_folders_are_collected_and_live_ones_kept(tmp_path):
    from jumpstart_site import queue
    from jumpstart_site.store import open_store
    from jumpstart_site.worker import folders

    engine = open_store(f"sqlite:///{tmp_path / 'f.db'}")
    live_job, done_job, old_job = _job_for(engine, 3)
    assert queue.claim(engine, "w-000000000001").job_id == live_job
    assert queue.claim(engine, "w-000000000002").job_id == done_job
    assert queue.finish(engine, done_job, "w-000000000002")
    jobs = tmp_path / "jobs"
    keep = jobs / f"{live_job}-1-aaaaaa"
    stale_attempt = jobs / f"{live_job}-0-bbbbbb"  # an attempt number the job has moved past
    finished = jobs / f"{done_job}-1-cccccc"
    unknown = jobs / f"{old_job + 100}-1-dddddd"  # no such job
    for d in (keep, stale_attempt, finished, unknown):
        d.mkdir(parents=True)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious").write_text("x")
    link = jobs / f"{old_job}-1-eeeeee"
    link.symlink_to(outside)  # a link named like a job folder: unlinked, never followed
    removed = folders.collect_abandoned(engine, tmp_path, stale_s=60)
    assert sorted(removed) == sorted(p.name for p in (stale_attempt, finished, unknown, link))
    assert keep.is_dir() and (outside / "precious").exists()
    assert folders.collect_abandoned(engine, tmp_path, stale_s=0.0) == [keep.name]  # its heartbeat aged
    engine.dispose()


def test_pending_jobs_say_they_wait_when_no_worker_is_alive(tmp_path):
    from fastapi.testclient import TestClient

    from jumpstart_site import create_app
    from jumpstart_site.worker import health

    app = create_app(tmp_path / "zoo", f"sqlite:///{tmp_path / 'w.db'}", data_dir=tmp_path / "data",
                     protocol="demo", bootstrap_reps=50)
    engine = app.state.site.engine
    (job_id,) = _job_for(engine)
    with TestClient(app) as client:
        body = client.get("/api/workers").json()
        assert body["alive"] == 0 and body["pending_jobs"] == 1 and body["waiting"] == "no live worker"
        page = client.get("/submissions").text
        assert "waiting: no live worker" in page and 'id="workers"' in page
        health.register(engine, "w-0123456789ab", stale_s=60, start_method="fork")
        body = client.get("/api/workers").json()
        assert body["alive"] == 1 and body["waiting"] is None, body
        assert body["workers"][0]["id"] == "w-0123456789ab" and body["workers"][0]["state"] == "idle"
        page = client.get("/submissions").text
        assert "waiting: no live worker" not in page and "Workers: 1 alive" in page
        assert socket.gethostname() not in json.dumps(body) + page
        health.register(engine, "w-0123456789ab", stale_s=0.01, start_method="fork")
        time.sleep(0.05)
        body = client.get("/api/workers").json()
        assert body["lost"] == 1 and body["alive"] == 0 and body["workers"][0]["state"] == "lost"
        assert client.get("/api/workers?x=1").status_code == 422


# ----------------------------------------------------------------- a real serve --workers 1
@pytest.fixture(scope="module")
def served(minari_dir, tmp_path_factory):
    """A zoo, two runs to submit, a token; then ``serve --workers 1`` on a free port."""
    import jumpstart_zoo as jz
    from jumpstart_site.auth import create_token
    from jumpstart_site.store import open_store
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    base = tmp_path_factory.mktemp("served")
    run = train("bc", CONTINUOUS, n_steps=2, seed=0, d3rlpy_kwargs=dict(TINY))
    jz.publish([export_run(run, base / "published", trial=0, search="random")], zoo=base / "zoo", verify=False)
    submitted = export_run(run, base / "submitted", trial=3, search="random")
    db = f"sqlite:///{base / 'site.db'}"
    engine = open_store(db)
    token = create_token(engine, "sam", rate_per_hour=1000)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**os.environ, "JUMPSTART_ZOO_HOME": str(base / "home")}
    log = (base / "serve.log").open("wb")
    proc = subprocess.Popen([EXE, "serve", "--zoo", str(base / "zoo"), "--db", db, "--data", str(base / "data"),
                             "--protocol", "demo", "--port", str(port), "--workers", "1",
                             "--restart-initial", "0.5", "--worker-arg=--heartbeat", "--worker-arg=0.5"],
                            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        def up() -> bool:
            try:
                return httpx.get(url + "/api/workers", timeout=5).json()["alive"] == 1
            except httpx.TransportError:
                assert proc.poll() is None, (base / "serve.log").read_text()[-3000:]
                return False

        _wait(up, timeout=180, every=0.3)
        yield {"url": url, "proc": proc, "base": base, "run": submitted, "token": token, "engine": engine,
               "data": base / "data", "log": base / "serve.log"}
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
        engine.dispose()


def _post(served, run: Path) -> dict:
    files = {n: (n, (run / n).read_bytes(), "application/octet-stream")
             for n in ("model.safetensors", "config.json", "provenance.json")}
    r = httpx.post(served["url"] + "/api/submissions", files=files, timeout=60,
                   headers={"Authorization": f"Bearer {served['token']}"})
    assert r.status_code == 201, r.text
    return r.json()


def _submission(served, sub: dict) -> dict:
    return httpx.get(served["url"] + f"/api/submissions/{sub['submission_id']}", timeout=10).json()


def test_serve_restarts_a_sigkilled_worker_and_every_job_finishes(served, tmp_path):
    url, data = served["url"], served["data"]
    before = httpx.get(url + "/api/workers", timeout=5).json()
    (w,) = [w for w in before["workers"] if w["alive"]]
    assert w["supervised"] and w["restarts"] == 0 and w["id"].startswith("w-")
    first = _post(served, reweighted_run(served["run"], tmp_path / "a", 1.5))

    def running_with_folder() -> list[Path]:
        return (_submission(served, first)["state"] == "RUNNING"
                and list(data.glob(f"jobs/{first['job_id']}-1-*/job.json")))

    _wait(running_with_folder, timeout=180, every=0.02)
    pid = w["pid"]
    os.kill(pid, signal.SIGSTOP)  # frozen mid-job: it cannot finish it any more
    below = _descendants(pid)
    os.kill(pid, signal.SIGKILL)
    second = _post(served, reweighted_run(served["run"], tmp_path / "b", 1.6))  # after the kill

    def restarted() -> dict | None:
        body = httpx.get(url + "/api/workers", timeout=5).json()
        row = next(r for r in body["workers"] if r["id"] == w["id"])
        return row if row["restarts"] == 1 and row["alive"] and row["pid"] != pid else None

    row = _wait(restarted, timeout=120, every=0.3)
    assert row["last_exit"].startswith("killed by signal SIGKILL"), row
    assert not any(_running(c) for c in below), "the dead worker's template and evaluation died with it"

    def done(sub: dict) -> dict | None:
        got = _submission(served, sub)
        return got if got["state"] in ("FINISHED", "FAILED") else None

    a, b = _wait(lambda: done(first), timeout=300, every=0.5), _wait(lambda: done(second), timeout=300, every=0.5)
    assert a["state"] == "FINISHED" and b["state"] == "FINISHED", (a["reason"], b["reason"])
    assert a["jobs"][-1]["attempts"] == 2 and a["jobs"][-1]["worker_id"] == w["id"]
    assert not list(data.glob("jobs/*")), "the dead attempt's folder and every finished one are gone"
    log = served["log"].read_text()
    assert f"worker {w['id']}: killed by signal SIGKILL" in log and f"job {first['job_id']}: re-queued" in log
    page = httpx.get(url + "/submissions", timeout=10).text
    assert "Workers: 1 alive" in page
    host = socket.gethostname()
    for text in (page, httpx.get(url + "/api/workers", timeout=5).text,
                 httpx.get(url + f"/submissions/{first['submission_id']}", timeout=10).text,
                 json.dumps(a)):
        assert host not in text
