"""The queue and its workers: atomic claims (SQLite and PostgreSQL), heartbeats, a killed worker,
the sandboxed child's limits, and a verified submission reaching the zoo and the leaderboard."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import CONTINUOUS, TINY, reweighted_run

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


def _auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def _parts(run_dir: Path, **extra: bytes) -> dict:
    files = {name: (name, (run_dir / name).read_bytes(), "application/octet-stream")
             for name in ("model.safetensors", "config.json", "provenance.json")}
    files.update({k.replace("_", "."): (k.replace("_", "."), v, "application/json") for k, v in extra.items()})
    return files


@pytest.fixture(scope="module")
def env(minari_dir, tmp_path_factory):
    """A zoo, a run to submit, a site (protocol ``demo``) and a token."""
    from fastapi.testclient import TestClient

    import jumpstart_zoo as jz
    from jumpstart_site import create_app
    from jumpstart_site.auth import create_token
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    base = tmp_path_factory.mktemp("worker")
    run = train("bc", CONTINUOUS, n_steps=2, seed=0, d3rlpy_kwargs=dict(TINY))
    jz.publish([export_run(run, base / "published", trial=0, search="random")], zoo=base / "zoo", verify=False)
    submitted = export_run(run, base / "submitted", trial=3, search="random")
    db = f"sqlite:///{base / 'site.db'}"
    app = create_app(base / "zoo", db, bootstrap_reps=50, data_dir=base / "data", protocol="demo")
    token = create_token(app.state.site.engine, "alice", rate_per_hour=1000)
    with TestClient(app) as client:
        yield {"base": base, "zoo": base / "zoo", "run": submitted, "db": db, "data": base / "data",
               "client": client, "token": token, "env_vars": dict(os.environ)}


def _worker(env, **kw):
    from eval_harness.protocol import load_protocol
    from jumpstart_site.worker import Worker, WorkerConfig

    kw.setdefault("protocol", load_protocol("demo"))
    return Worker(WorkerConfig(zoo=env["zoo"], db_url=env["db"], data_dir=env["data"],
                               heartbeat_s=0.5, **kw))


def _submit(env, run: Path, **extra: bytes) -> dict:
    r = env["client"].post("/api/submissions", files=_parts(run, **extra), headers=_auth(env["token"]))
    assert r.status_code == 201, r.text
    return r.json()


def _job(env, job_id: int):
    from sqlalchemy.orm import Session

    from jumpstart_site.store.models import Job

    with Session(env["client"].app.state.site.engine) as s:
        job = s.get(Job, job_id)
        s.expunge(job)
        return job


# ----------------------------------------------------------------- the whole path
def test_a_verified_submission_reaches_the_zoo_the_evaluations_and_the_leaderboard(env):
    import jumpstart_zoo as jz
    from jumpstart_zoo.manifest.evaluations import read_evaluations

    claimed = json.dumps({"normalized_score": 0.99}).encode()
    sub = _submit(env, env["run"], claimed_json=claimed)
    worker = _worker(env)
    assert worker.run_once() == sub["job_id"]
    job = _job(env, sub["job_id"])
    assert job.state == "FINISHED", job.reason
    assert "verified under demo" in job.reason
    if os.geteuid() == 0:  # root may always unshare its network namespace
        assert "network isolated" in job.reason and "NOT" not in job.reason
    pid = f"bc/{CONTINUOUS}/sub-{sub['submission_id']}"
    data = env["client"].get(f"/api/submissions/{sub['submission_id']}").json()
    assert data["tier"] == "verified" and data["policy_id"] == pid
    measured = data["verified_score"]
    assert measured is not None and measured != 0.99 and data["claimed"]["normalized_score"] == 0.99
    # the zoo: published, its provenance's evaluation is the measured one, the row and the MCAP log
    info = jz.info(pid, zoo=env["zoo"])
    assert info.provenance["evaluation"]["normalized_score"] == pytest.approx(measured)
    assert "site submission" in info.provenance["evaluation"]["source"]
    evs = read_evaluations(env["zoo"]).to_pylist()
    row = next(r for r in evs if r["policy_id"] == pid)
    assert row["protocol_id"] == worker.config.protocol.id and row["n_episodes"] == 10
    assert Path(row["mcap_path"]).is_file() and Path(row["mcap_path"]).is_relative_to(env["zoo"])
    from eval_harness.audit import audit

    assert audit(row["mcap_path"]).episodes == 10  # raises AuditError on any mismatch
    policy = jz.load(pid, zoo=env["zoo"])
    assert policy.algorithm == "bc"
    # the site's pages: the results leaderboard lists it as verified, beside the claim
    results = env["client"].get("/api/results?tier=verified").json()["results"]
    assert [r["policy_id"] for r in results] == [pid]
    page = env["client"].get(f"/submissions/{sub['submission_id']}").text
    assert "FINISHED" in page and "verified" in page and pid in page
    policy_page = env["client"].get(f"/policies/{pid}")
    assert policy_page.status_code == 200 and 'id="tier" class="tier">verified<' in policy_page.text
    assert env["client"].get(f"/api/policies/{pid}").json()["tier"] == "verified"
    assert env["client"].get(f"/api/policies/bc/{CONTINUOUS}/trial-0").json()["tier"] == "claimed"
    assert pid in env["client"].get(f"/datasets/{CONTINUOUS}").text
    assert [r["policy_id"] for r in env["client"].get("/api/home").json()["verified"]] == [pid]
    assert not list((env["data"] / "jobs").glob("*")), "job folders are removed"


def test_weights_that_do_not_fit_their_config_are_refused_before_storage(env, tmp_path):
    """The header is self-consistent and bound to the config, but one layer is a row short."""
    from safetensors.torch import load_file, save_file

    from jumpstart_zoo.hashing import sha256_bytes

    run = reweighted_run(env["run"], tmp_path / "misfit", 1.1)
    tensors = load_file(str(run / "model.safetensors"))
    name = next(k for k, v in tensors.items() if v.ndim == 2)
    tensors[name] = tensors[name][:-1].contiguous()
    cfg_sha = sha256_bytes((run / "config.json").read_bytes())
    save_file(tensors, str(run / "model.safetensors"), metadata={"format": "jumpstart-zoo",
                                                                "config_sha256": cfg_sha, "backend": "d3rlpy"})
    r = env["client"].post("/api/submissions", files=_parts(run), headers=_auth(env["token"]))
    assert r.status_code == 422, r.text
    assert "do not match model.safetensors" in r.json()["error"]["message"] and name in r.json()["error"]["message"]
    # a config asking for a 20,000-wide network is compared on torch's meta device: nothing allocated
    cfg = json.loads((run / "config.json").read_text())
    cfg["backend_config"]["config"]["params"]["encoder_factory"]["params"]["hidden_units"] = [20000, 20000]
    cfg_bytes = json.dumps(cfg).encode()
    save_file(load_file(str(env["run"] / "model.safetensors")), str(run / "model.safetensors"),
              metadata={"format": "jumpstart-zoo", "config_sha256": sha256_bytes(cfg_bytes), "backend": "d3rlpy"})
    (run / "config.json").write_bytes(cfg_bytes)
    import resource

    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    r = env["client"].post("/api/submissions", files=_parts(run), headers=_auth(env["token"]))
    assert r.status_code == 422 and "(20000,)" in r.json()["error"]["message"], r.text
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000  # KiB: not 3 GB


def _wide_run(base: Path, width: int) -> Path:
    """A BC run of the submitted kind whose two hidden layers are ``width`` wide (its weights
    alone take ``4 * width**2`` bytes, and its evaluation several times that)."""
    import d3rlpy

    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    run = train("bc", CONTINUOUS, n_steps=1, seed=0, d3rlpy_kwargs={
        "batch_size": 8, "encoder_factory": d3rlpy.models.VectorEncoderFactory(hidden_units=[width, width])})
    return export_run(run, base, trial=7, search="random")


def test_an_evaluation_past_the_memory_limit_is_stopped_and_one_under_it_finishes(env, tmp_path):
    """The address-space limit bounds the forked child's whole address space, the template's
    pre-imported torch and d3rlpy included: 320 MiB beyond them lets the small policy's evaluation
    finish, and stops the one whose 6000-wide layers (144 MB of weights) need several times that."""
    from jumpstart_site.worker import Limits

    small = _submit(env, reweighted_run(env["run"], tmp_path / "small", 1.2))
    wide = _submit(env, _wide_run(tmp_path / "wide", 6000))
    worker = _worker(env)
    worker.start()
    assert worker.start_method == "fork" and worker.forkserver is not None
    limit = worker.forkserver.vm_bytes + 320 * 2**20
    worker.config.limits = Limits(address_space_bytes=limit)
    assert worker.run_once() == small["job_id"]
    job = _job(env, small["job_id"])
    assert job.state == "FINISHED", job.reason
    assert worker.run_once() == wide["job_id"]
    job = _job(env, wide["job_id"])
    assert job.state == "FAILED", job.reason
    reason = job.reason.lower()
    assert any(k in reason for k in ("memoryerror", "can't allocate memory", "cannot allocate memory",
                                     "could not allocate memory", "(cpu-time or memory limit)")), job.reason
    assert "importerror" not in reason and "modulenotfound" not in reason, job.reason
    from jumpstart_site.errors import JobError

    with pytest.raises(JobError, match="raise --memory-gb"):  # a limit the template alone exceeds
        _worker(env, limits=Limits(address_space_bytes=worker.forkserver.vm_bytes)).start()
    worker.close()


def test_the_sandbox_has_no_network_where_the_kernel_allows(tmp_path):
    from jumpstart_site.worker.sandbox import Limits, run_sandboxed

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        code = (f"import socket\ntry:\n socket.create_connection(('127.0.0.1', {port}), timeout=2)\n"
                " raise SystemExit(0)\nexcept OSError:\n raise SystemExit(7)\n")
        out = run_sandboxed([sys.executable, "-c", code], Limits(), cwd=tmp_path, env=dict(os.environ))
        if os.geteuid() == 0:
            assert out.network_isolated
        assert out.returncode == (7 if out.network_isolated else 0), out
        free = run_sandboxed([sys.executable, "-c", code], Limits(isolate_network=False), cwd=tmp_path,
                             env=dict(os.environ))
        assert free.returncode == 0 and not free.network_isolated


def test_the_wall_clock_limit_kills_the_child(tmp_path):
    from jumpstart_site.worker.sandbox import Limits, run_sandboxed

    out = run_sandboxed([sys.executable, "-c", "import time; time.sleep(60)"], Limits(wall_s=1.0),
                        cwd=tmp_path, env=dict(os.environ), tick_s=0.2)
    assert out.timed_out and out.wall_s < 10 and "wall-clock" in out.reason


# ----------------------------------------------------------------- the fork server
@pytest.fixture(scope="module")
def probes():
    """A fork server whose children run ``tests/sandbox_probes.py`` (after the real preload)."""
    from jumpstart_site.worker.forkserver import ForkServer

    here = str(Path(__file__).resolve().parent)
    server = ForkServer({**os.environ, "PYTHONPATH": os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])},
                        entry="sandbox_probes:main")
    server.start()
    yield server
    server.close()


def _probe(server, folder: Path, limits, **args):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "probe.json").write_text(json.dumps(args))
    return server.run(folder, limits, tick_s=0.2)


def test_a_forked_child_is_confined_before_it_touches_the_job(probes, tmp_path):
    from jumpstart_site.worker.sandbox import Limits

    limit = probes.vm_bytes + 512 * 2**20
    out = _probe(probes, tmp_path / "job", Limits(address_space_bytes=limit, cpu_s=77, max_files=99),
                 probe="inspect")
    assert out.returncode == 0, out.stderr_tail
    seen = json.loads((tmp_path / "job" / "probe-out.json").read_text())
    assert seen["as"] == [limit, limit] and seen["cpu"] == [77, 82] and seen["core"] == [0, 0]
    assert seen["nofile"] == [99, 99]
    assert seen["sid"] == seen["pid"] == seen["pgid"], "a session of its own"
    assert seen["ppid"] == probes.proc.pid, "forked from the template"
    assert set(seen["fds"]) <= {0, 1, 2, 3}, seen["fds"]  # 3: the listing's own descriptor
    assert seen["threads"] == 1 and seen["torch_imported"] and seen["cwd"] == str(tmp_path / "job")
    assert probes.vm_bytes > 500 * 2**20, "torch and d3rlpy were imported before the fork"


def test_the_forked_child_has_no_network_where_the_kernel_allows(probes, tmp_path):
    from jumpstart_site.worker.sandbox import Limits

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        out = _probe(probes, tmp_path / "a", Limits(), probe="network", port=port)
        if os.geteuid() == 0:
            assert out.network_isolated
        assert out.returncode == (7 if out.network_isolated else 0), out
        free = _probe(probes, tmp_path / "b", Limits(isolate_network=False), probe="network", port=port)
        assert free.returncode == 0 and not free.network_isolated


def test_the_memory_limit_stops_a_forked_allocation_past_it(probes, tmp_path):
    """RLIMIT_AS is set after the fork, absolute: the template's mappings count against it.
    256 MiB beyond them: 64 MiB can be allocated, twice the whole limit cannot."""
    from jumpstart_site.worker.sandbox import Limits

    limits = Limits(address_space_bytes=probes.vm_bytes + 256 * 2**20)
    ok = _probe(probes, tmp_path / "ok", limits, probe="allocate", bytes=64 * 2**20)
    assert ok.returncode == 0, ok.stderr_tail
    big = _probe(probes, tmp_path / "big", limits, probe="allocate", bytes=2 * limits.address_space_bytes)
    assert big.returncode == 3, big.stderr_tail
    assert json.loads((tmp_path / "big" / "error.json").read_text())["type"] == "MemoryError"
    assert not (tmp_path / "big" / "probe-out.json").exists()


def test_the_wall_clock_and_a_taken_job_kill_the_forked_child(probes, tmp_path):
    from jumpstart_site.worker.sandbox import Limits

    out = _probe(probes, tmp_path / "wall", Limits(wall_s=1.0), probe="sleep", seconds=60)
    assert out.timed_out and out.wall_s < 15 and "wall-clock" in out.reason
    pid = json.loads((tmp_path / "wall" / "probe-out.json").read_text())["pid"]
    assert not _running(pid)
    folder = tmp_path / "taken"
    folder.mkdir()
    (folder / "probe.json").write_text(json.dumps({"probe": "sleep", "seconds": 60}))
    ticks = []
    out = probes.run(folder, Limits(), tick=lambda: ticks.append(1) or len(ticks) < 3, tick_s=0.2)
    assert not out.timed_out and out.returncode == -signal.SIGKILL and len(ticks) == 3
    assert probes.alive, "the template serves the next job"


def test_a_child_dies_with_its_template_and_a_new_template_serves_the_next(probes, tmp_path):
    from jumpstart_site.worker.forkserver import ForkServerError
    from jumpstart_site.worker.sandbox import Limits

    folder = tmp_path / "orphan"
    folder.mkdir()
    (folder / "probe.json").write_text(json.dumps({"probe": "sleep", "seconds": 60}))
    errors: list[BaseException] = []

    def run() -> None:
        try:
            probes.run(folder, Limits(), tick_s=0.2)
        except BaseException as exc:  # noqa: BLE001 - checked below
            errors.append(exc)

    t = threading.Thread(target=run)
    t.start()
    deadline = time.monotonic() + 60
    while not (folder / "probe-out.json").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    pid = json.loads((folder / "probe-out.json").read_text())["pid"]
    os.kill(probes.proc.pid, signal.SIGKILL)
    t.join(timeout=30)
    assert errors and isinstance(errors[0], ForkServerError), errors
    deadline = time.monotonic() + 10
    while _running(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _running(pid), "the child outlived its template"
    probes.start()
    again = _probe(probes, tmp_path / "again", Limits(), probe="inspect")
    assert again.returncode == 0


# ----------------------------------------------------------------- a worker killed mid-job
def _children_of(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                stat = (p / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(p.name))
    return out


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        kids = _children_of(todo.pop())
        out += kids
        todo += kids
    return out


def _running(pid: int) -> bool:
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False


@pytest.mark.parametrize("start", ["fork", "spawn"])
def test_a_job_whose_worker_was_killed_is_requeued_and_finished_by_another(env, tmp_path, start):
    """SIGKILL to the worker alone: its template and the evaluation it forked die with it; the
    job is re-queued once its heartbeat is stale, the dead attempt's folder is collected."""
    import dataclasses

    from sqlalchemy import create_engine, update

    from eval_harness.protocol import load_protocol, save_protocol
    from jumpstart_site.store.models import Job

    run = reweighted_run(env["run"], tmp_path / "killed", 1.3 if start == "fork" else 1.31)
    sub = _submit(env, run)
    # The demo protocol's evaluation of this policy ends in well under a second once forked, a
    # window a loaded machine's polling can miss: this job runs one env over many episodes instead
    # (seconds), so the worker is always caught mid-evaluation.
    slow = dataclasses.replace(load_protocol("demo"), episodes=400, num_envs=1, name="slow-demo")
    slow_file = save_protocol(slow, tmp_path / "slow.json")
    engine = create_engine(env["db"])
    with engine.begin() as c:
        c.execute(update(Job).where(Job.id == sub["job_id"]).values(protocol_id=slow.id))
    engine.dispose()
    proc = subprocess.Popen([EXE, "worker", "--zoo", str(env["zoo"]), "--db", env["db"], "--data",
                             str(env["data"]), "--protocol", str(slow_file), "--heartbeat", "0.5", "--start", start],
                            env=env["env_vars"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    want = 2 if start == "fork" else 1  # worker → template → evaluation, or worker → evaluation
    try:
        deadline = time.monotonic() + 180
        below: list[int] = []
        while time.monotonic() < deadline:
            job = _job(env, sub["job_id"])
            below = _descendants(proc.pid)
            if job.state == "RUNNING" and len(below) >= want and list((env["data"] / "jobs").glob(
                    f"{sub['job_id']}-1-*/job.json")):
                break
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            time.sleep(0.2)
        assert job.state == "RUNNING" and len(below) >= want, "the worker never started the job's child"
        os.kill(proc.pid, signal.SIGKILL)  # the worker only: what it started must die with it
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while any(_running(c) for c in below) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_running(c) for c in below), "the template or the evaluation outlived its worker"
    assert _job(env, sub["job_id"]).state == "RUNNING"  # nobody knows yet
    assert list((env["data"] / "jobs").glob(f"{sub['job_id']}-1-*")), "the dead attempt's folder"
    rescuer = _worker(env, stale_s=1.0, start_method=start, protocol=slow)
    time.sleep(1.2)
    assert rescuer.run_once() == sub["job_id"]
    job = _job(env, sub["job_id"])
    assert job.state == "FINISHED" and job.attempts == 2, job.reason
    assert job.worker_id == rescuer.id and job.worker_id.startswith("w-")
    assert socket.gethostname() not in job.worker_id
    assert not list((env["data"] / "jobs").glob(f"{sub['job_id']}-*")), "every attempt's folder is gone"
    rescuer.close()


# ----------------------------------------------------------------- the queue itself
@pytest.fixture(params=["sqlite", "postgresql"])
def store_url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'q.db'}"
    return request.getfixturevalue("postgres_url")


def _jobs(engine, n: int) -> list[int]:
    from sqlalchemy.orm import Session

    from jumpstart_site.store.models import Job, Submission

    with Session(engine) as s, s.begin():
        sub = Submission(algorithm="bc", dataset=CONTINUOUS, model_sha256="a" * 64, model_size=1,
                         config_sha256="b" * 64, provenance_sha256="c" * 64)
        s.add(sub)
        s.flush()
        jobs = [Job(submission_id=sub.id, protocol_id="p-x") for _ in range(n)]
        s.add_all(jobs)
        s.flush()
        return [j.id for j in jobs]


def test_concurrent_workers_claim_every_job_exactly_once(store_url):
    from jumpstart_site import queue
    from jumpstart_site.store import open_store

    engine = open_store(store_url)
    ids = _jobs(engine, 40)
    claims: dict[str, list[int]] = {}
    errors: list[BaseException] = []

    def work(name: str) -> None:
        mine = claims.setdefault(name, [])
        try:
            while (c := queue.claim(engine, name)) is not None:
                mine.append(c.job_id)
                assert queue.finish(engine, c.job_id, name)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(f"w{i}",)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    got = [j for js in claims.values() for j in js]
    assert sorted(got) == sorted(ids), "every job claimed exactly once"
    engine.dispose()


def test_stale_jobs_are_requeued_then_failed_after_three_attempts(store_url):
    from jumpstart_site import queue
    from jumpstart_site.store import open_store

    engine = open_store(store_url)
    (job_id,) = _jobs(engine, 1)
    for attempt in range(1, queue.MAX_ATTEMPTS + 1):
        c = queue.claim(engine, f"dead-{attempt}")
        assert c is not None and c.attempt == attempt
        time.sleep(0.05)
        assert queue.requeue_stale(engine, timeout_s=0.01) == [job_id]
    from sqlalchemy.orm import Session

    from jumpstart_site.store.models import Job

    with Session(engine) as s:
        job = s.get(Job, job_id)
        assert job.state == "FAILED" and "3 times" in job.reason
    assert queue.claim(engine, "late") is None
    assert not queue.finish(engine, job_id, "dead-3"), "a presumed-dead worker cannot overwrite the outcome"
    engine.dispose()


def test_the_worker_and_token_commands_refuse_bad_input_in_one_line(tmp_path):
    db = f"sqlite:///{tmp_path / 'cli.db'}"
    env = {**os.environ, "JUMPSTART_ZOO_HOME": str(tmp_path / "home")}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([EXE, *args], capture_output=True, text=True, env=env, timeout=120)

    made = run("token", "create", "--name", "bob", "--db", db)
    token = made.stdout.strip()
    assert made.returncode == 0 and token.startswith("jz_") and len(token) == 46
    from jumpstart_site.auth import authenticate
    from jumpstart_site.store import open_store

    engine = open_store(db)
    assert authenticate(engine, token).name == "bob"
    assert token not in (tmp_path / "cli.db").read_bytes().decode("latin-1"), "only the hash is stored"
    assert run("token", "revoke", token, "--db", db).returncode == 0
    for args, needle in ((("token", "revoke", token, "--db", db), "unknown or already revoked"),
                         (("token", "create", "--name", " ", "--db", db), "invalid name"),
                         (("worker", "--db", "bogus://x", "--once"), "cannot create an engine"),
                         (("worker", "--db", db, "--protocol", "nope", "--once"), "jumpstart-study"),
                         (("worker", "--db", db, "--start", "forks", "--once"), "not one of: fork, spawn"),
                         (("worker", "--db", db, "--id", "myhost:1", "--once"), "12 lowercase hex digits")):
        out = run(*args)
        assert out.returncode == 2 and needle in out.stderr, (args, out.stderr)
        assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    # known only once the template has imported everything: its log, then one line, exit 2
    out = run("worker", "--db", db, "--memory-gb", "0.6", "--once")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert "raise --memory-gb, or use --start spawn" in out.stderr.strip().splitlines()[-1]
    engine.dispose()


def test_the_whole_path_on_postgresql(env, postgres_url, tmp_path):
    """Site and worker on one PostgreSQL database: submitted, claimed, verified, published."""
    import shutil

    from fastapi.testclient import TestClient

    import jumpstart_zoo as jz
    from eval_harness.protocol import load_protocol
    from jumpstart_site import create_app
    from jumpstart_site.auth import create_token
    from jumpstart_site.worker import Worker, WorkerConfig

    zoo = tmp_path / "zoo"
    shutil.copytree(env["zoo"], zoo)
    run = reweighted_run(env["run"], tmp_path / "pg", 1.4)
    app = create_app(zoo, postgres_url, bootstrap_reps=50, data_dir=tmp_path / "data", protocol="demo")
    with TestClient(app) as client:
        token = create_token(app.state.site.engine, "pat")
        r = client.post("/api/submissions", files=_parts(run), headers=_auth(token))
        assert r.status_code == 201, r.text
        worker = Worker(WorkerConfig(zoo=zoo, db_url=postgres_url, data_dir=tmp_path / "data",
                                     protocol=load_protocol("demo"), heartbeat_s=0.5))
        assert worker.run_once() == r.json()["job_id"]
        data = client.get(f"/api/submissions/{r.json()['submission_id']}").json()
        assert data["state"] == "FINISHED" and data["tier"] == "verified", data["reason"]
        assert jz.info(data["policy_id"], zoo=zoo).provenance["evaluation"]["normalized_score"] == \
            pytest.approx(data["verified_score"])
        worker.engine.dispose()
