"""Batch re-evaluation and sweeps on a real two-node Ray cluster on this machine.

One module-scoped cluster (``ray.cluster_utils.Cluster``: a head and a second node, separate
raylet processes with their own ports, 1 CPU each, on loopback) serves every test here; its
teardown shuts it down and checks with ``ps`` that no process it started is left.

Loopback: Ray replaces ``127.0.0.1`` by this machine's address, for nodes and drivers alike,
unless ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (Ray's switch for machines where a cluster
stays on loopback); the fixture sets it in the environment every Ray process here inherits
(the nodes, the CLI drivers the tests start, and Ray in this process) and checks that every
node's address is 127.0.0.1. The batch's node-kill test
runs after the other batch tests (file order): after it the cluster has only its head, and the
sweep's node-kill test adds a node of its own to kill.
"""

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from conftest import ALGO_CASES, CONTINUOUS, DISCRETE, tree_snapshot

import jumpstart_zoo as jz
from eval_harness import Protocol, save_protocol
from eval_harness.batch import batch_evaluate
from jumpstart_zoo.errors import IntegrityError, InvalidOption
from jumpstart_zoo.manifest.evaluations import read_evaluations

BIN = Path(sys.executable).parent
#: Ray's switch that keeps a cluster's nodes and drivers on loopback when set to 0.
LOOPBACK = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
QUICK = Protocol(episodes=2, num_envs=2, max_episode_steps=15, name="ray-quick")


def _processes() -> dict[int, tuple[int, str]]:
    """``{pid: (parent pid, command line)}`` of this machine's processes (``ps``, full width)."""
    out = subprocess.run(["ps", "-ww", "-eo", "pid=,ppid=,args="], capture_output=True, text=True,
                         check=True).stdout
    table = {}
    for line in out.splitlines():
        pid, ppid, *args = line.split(None, 2)
        table[int(pid)] = (int(ppid), args[0] if args else "")
    return table


def _ray_processes(marker: str, known: set[int]) -> set[int]:
    """Live pids of the cluster: command line names its temp dir, a descendant of one, or known.

    Ray's workers rename themselves (``ray::IDLE``), so they are found as the raylets' children.
    """
    table = _processes()
    found = {pid for pid, (_, args) in table.items() if marker in args} | (known & set(table))
    grew = True
    while grew:
        kids = {pid for pid, (ppid, _) in table.items() if ppid in found} - found
        found |= kids
        grew = bool(kids)
    return found


class RayCluster:
    """The test cluster: ``c`` (``ray.cluster_utils.Cluster``), ``second`` (its second node).

    :meth:`track` remembers the cluster's live processes (call it before killing a node: the
    node's workers lose their parent then).
    """

    def __init__(self, c, second, marker):
        self.c, self.second, self.marker = c, second, marker
        self.seen: set[int] = set()

    def track(self) -> set[int]:
        self.seen |= _ray_processes(self.marker, self.seen)
        return self.seen


@pytest.fixture(scope="module")
def cluster(minari_dir, tmp_path_factory):
    """:class:`RayCluster`: a head and a second node, 1 CPU each."""
    import ray
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    # Ray puts its sockets under temp_dir and refuses a socket path over 107 bytes: a short
    # folder directly in the temp dir (an xdist worker's pytest folder is too deep)
    temp_dir = tempfile.mkdtemp(prefix="rc")
    home = tmp_path_factory.mktemp("ray_home")
    # Ray's default temp folder, which ``Cluster`` writes the cluster's address into whatever
    # ``temp_dir`` says (``<RAY_TMPDIR>/ray/ray_current_cluster``) and which does not exist on a
    # machine no Ray process has run on: a fresh one of the test session's, made here.
    ray_tmp = tmp_path_factory.mktemp("raytmp")
    (ray_tmp / "ray").mkdir()
    saved = {k: os.environ.get(k) for k in ("JUMPSTART_ZOO_HOME", LOOPBACK, "RAY_TMPDIR")}
    os.environ["RAY_TMPDIR"] = str(ray_tmp)
    os.environ["JUMPSTART_ZOO_HOME"] = str(home)  # the nodes' own environment (tests forward theirs)
    os.environ[LOOPBACK] = "0"  # every node and driver on 127.0.0.1 (the module's docstring)
    was_cluster, ray_constants.ENABLE_RAY_CLUSTER = ray_constants.ENABLE_RAY_CLUSTER, False
    c = None
    rc = None
    try:
        c = Cluster(initialize_head=True, head_node_args={
            "num_cpus": 1, "include_dashboard": False,
            "temp_dir": temp_dir, "object_store_memory": 100 * 1024**2,
            "_system_config": {"health_check_period_ms": 500, "health_check_failure_threshold": 4,
                               "health_check_initial_delay_ms": 0}})
        second = c.add_node(num_cpus=1, object_store_memory=100 * 1024**2)
        c.wait_for_nodes()
        assert c.address.startswith("127.0.0.1:"), c.address
        assert {c.head_node.node_ip_address, second.node_ip_address} == {"127.0.0.1"}
        rc = RayCluster(c, second, temp_dir)
        assert len(rc.track()) >= 3, "the cluster's processes do not name its temp dir"
        yield rc
    finally:
        started = rc.track() if rc is not None else _ray_processes(temp_dir, set())
        if ray.is_initialized():
            ray.shutdown()
        if c is not None:
            c.shutdown()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        ray_constants.ENABLE_RAY_CLUSTER = was_cluster
        deadline = time.time() + 30
        while _ray_processes(temp_dir, started) and time.time() < deadline:
            time.sleep(0.2)
        left = _ray_processes(temp_dir, started)
        table = _processes()
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        shutil.rmtree(temp_dir, ignore_errors=True)
        assert not left, f"Ray processes left after shutdown: {[table.get(p) for p in left]}"


@pytest.fixture(scope="module")
def zoo24(run_dirs, tmp_path_factory):
    """A zoo of 24 tiny policies: every trained case as seed-0 and again as seed-1."""
    z = tmp_path_factory.mktemp("zoo24") / "zoo"
    cases = [(a, d) for a, d, _ in ALGO_CASES]
    jz.publish([run_dirs[c] for c in cases], zoo=z)
    for a, d in cases:
        jz.publish(run_dirs[(a, d)], zoo=z, policy_id=f"{a}/{d}/seed-1")
    assert len(jz.list_policies(zoo=z)) == 24
    return z


def _copy(zoo, dest):
    shutil.copytree(zoo, dest)
    return dest


SAME = ("normalized_score", "return_mean", "return_std", "n_episodes", "returns", "lengths",
        "seeds", "r_random", "r_expert", "env_id", "model_sha256", "protocol")


def test_ray_batch_cli_on_the_cluster(cluster, zoo24, tmp_path):
    """``jumpstart-eval batch --executor ray --ray-address`` records, then resumes."""
    c = cluster.c
    zoo = _copy(zoo24, tmp_path / "zoo")
    proto = save_protocol(QUICK, tmp_path / "quick.json")
    cmd = [str(BIN / "jumpstart-eval"), "batch", "--zoo", str(zoo), "--filter", "algorithm=cql",
           "--protocol", str(proto), "--executor", "ray", "--ray-address", c.address, "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert sorted(out["evaluated"]) == sorted(f"cql/{d}/seed-{k}" for d in (CONTINUOUS, DISCRETE)
                                              for k in (0, 1))
    assert out["failed"] == [] and len(out["nodes"]) == 4
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and json.loads(r.stdout.strip().splitlines()[-1])["evaluated"] == []
    assert read_evaluations(zoo).num_rows == 4


def test_sweep_on_two_nodes_publishes_from_the_driver(cluster, tmp_path):
    """``sweep(executor="ray", ray_address=...)``: trials run on both nodes, the driver
    publishes them (the trials get no zoo path), the study and zoo agree."""
    import optuna

    from jumpstart_zoo.train.sweep import sweep

    c, second = cluster.c, cluster.second
    proto = str(save_protocol(Protocol(episodes=2, num_envs=2, name="q"), tmp_path / "q.json"))
    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    report = sweep("bc", CONTINUOUS, trials=3, search="random", storage=storage, steps=2,
                   d3rlpy_kwargs={"batch_size": 8}, protocol=proto, zoo=zoo, progress=False,
                   executor="ray", ray_address=c.address)
    assert report.completed == [0, 1, 2] and not report.failed
    study = optuna.load_study(study_name=report.study_name, storage=storage)
    for t in study.get_trials(deepcopy=False):
        assert t.state == optuna.trial.TrialState.COMPLETE
        info = jz.info(f"bc/{CONTINUOUS}/trial-{t.number}", zoo=zoo)
        assert info.row["normalized_score"] == pytest.approx(t.value)
        assert info.provenance["trial"] == t.number
        jz.load(f"bc/{CONTINUOUS}/trial-{t.number}", zoo=zoo)  # every file verified
    assert set(report.nodes) == {0, 1, 2} and second.node_id in report.nodes.values()


def test_batch_on_two_nodes_survives_losing_one(cluster, zoo24, tmp_path, capfd):
    """24 policies as Ray tasks spread over both nodes; the second node is killed after the first
    results arrive (one of them from it); the tasks it held are retried on the head; every result
    is recorded once, equal to a local run's, its log written by the driver."""
    from eval_harness.audit import audit

    c, second = cluster.c, cluster.second
    zoo = _copy(zoo24, tmp_path / "zoo")
    local_zoo = _copy(zoo24, tmp_path / "local")
    before = tree_snapshot(zoo)
    manifest_before = jz.Registry(zoo).manifest().to_pylist()
    seen: list[tuple[str, str]] = []
    killed_at: list[int] = []

    def on_result(pid, node):
        seen.append((pid, node))
        if not killed_at and len(seen) >= 3 and any(n == second.node_id for _, n in seen):
            cluster.track()
            c.remove_node(second, allow_graceful=False)
            killed_at.append(len(seen))

    t0 = time.time()
    report = batch_evaluate(zoo, QUICK, mcap_dir=tmp_path / "logs", executor="ray",
                            ray_address=c.address, max_retries=3, on_result=on_result,
                            progress=False)
    ray_s = time.time() - t0
    ids = sorted(jz.list_policies(zoo=zoo)["policy_id"])
    assert not report.failed and not report.duplicates and not report.skipped
    assert sorted(report.evaluated) == ids and len(report.evaluated) == 24
    assert killed_at and killed_at[0] < 12, "the kill came too late to matter"
    ran_there = [pid for pid, n in seen[:killed_at[0]] if n == second.node_id]
    assert ran_there, "no task ran on the second node"
    # Ray's driver says so when it reruns a task of the dead node (the kill mattered).
    said = capfd.readouterr()
    assert "so the task will be retried" in said.out + said.err
    head = c.head_node.node_id
    assert {n for _, n in seen[killed_at[0]:]} == {head}  # after the kill: only the head is left
    ev = read_evaluations(zoo)
    assert ev.num_rows == 24 and sorted(ev.column("policy_id").to_pylist()) == ids
    # Only the zoo's manifests folder changed (its evaluations), not the policies' rows or files.
    after = tree_snapshot(zoo)
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed and all(k.startswith("manifests/") for k in changed), changed
    assert jz.Registry(zoo).manifest().to_pylist() == manifest_before
    rows = {r["policy_id"]: r for r in ev.to_pylist()}
    for pid in ids:
        log = Path(rows[pid]["mcap_path"])
        assert log.parent == tmp_path / "logs" and log.is_file()
    for pid in ids[:3]:
        assert audit(rows[pid]["mcap_path"]).policy_id == pid
    # A local run of the same batch gives the same results.
    t0 = time.time()
    local = batch_evaluate(local_zoo, QUICK, progress=False)
    local_s = time.time() - t0
    assert sorted(local.evaluated) == ids
    lrows = {r["policy_id"]: r for r in read_evaluations(local_zoo).to_pylist()}
    for pid in ids:
        assert {k: rows[pid][k] for k in SAME} == {k: lrows[pid][k] for k in SAME}, pid
    print(f"ray batch {ray_s:.1f} s (node killed after {killed_at[0]}), local {local_s:.1f} s")
    # Resumable like the local batch: a rerun records nothing and starts no task.
    again = batch_evaluate(zoo, QUICK, executor="ray", ray_address=c.address, progress=False)
    assert again.evaluated == [] and len(again.skipped) == 24
    assert read_evaluations(zoo).num_rows == 24


def test_sweep_survives_losing_a_node(cluster, tmp_path):
    """A sweep trial whose node is killed while it trains is restarted by Tune on the head; every
    trial completes and is published once, the study and zoo agree. (Runs after the batch's
    node kill: it adds a fresh node and kills that one.)"""
    import threading

    import optuna
    from ray._private import ray_constants

    from jumpstart_zoo.train.sweep import sweep

    c = cluster.c
    third = c.add_node(num_cpus=1, object_store_memory=100 * 1024**2)
    c.wait_for_nodes()
    assert third.node_ip_address == "127.0.0.1"
    raylet = third.all_processes[ray_constants.PROCESS_TYPE_RAYLET][0].process.pid
    cluster.track()
    killed: list[str] = []
    stop = threading.Event()

    def kill_when_a_trial_runs_there():
        while not stop.is_set():  # a Tune trial is an ImplicitFunc actor, a child of the raylet
            there = [a for ppid, a in _processes().values() if ppid == raylet and "ImplicitFunc" in a]
            if there:
                cluster.track()
                c.remove_node(third, allow_graceful=False)
                killed.append(there[0])
                return
            time.sleep(0.05)

    watcher = threading.Thread(target=kill_when_a_trial_runs_there, daemon=True)
    watcher.start()
    proto = str(save_protocol(Protocol(episodes=2, num_envs=2, name="q"), tmp_path / "q.json"))
    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    try:
        report = sweep("bc", CONTINUOUS, trials=4, search="random", storage=storage, steps=200,
                       d3rlpy_kwargs={"batch_size": 8}, protocol=proto, zoo=zoo, progress=False,
                       executor="ray", ray_address=c.address)
    finally:
        stop.set()
        watcher.join(timeout=30)
    assert killed, "no trial ran on the added node before the sweep ended"
    assert report.completed == [0, 1, 2, 3] and not report.failed
    assert third.node_id not in report.nodes.values()  # its trial's result came from the head
    study = optuna.load_study(study_name=report.study_name, storage=storage)
    assert [t.state for t in study.get_trials(deepcopy=False)] == [optuna.trial.TrialState.COMPLETE] * 4
    ids = list(jz.list_policies(zoo=zoo)["policy_id"])
    assert sorted(ids) == [f"bc/{CONTINUOUS}/trial-{n}" for n in range(4)]  # each once
    for t in study.get_trials(deepcopy=False):
        info = jz.info(f"bc/{CONTINUOUS}/trial-{t.number}", zoo=zoo)
        assert info.row["normalized_score"] == pytest.approx(t.value)
        jz.load(info.row["policy_id"], zoo=zoo)


def test_the_worker_gets_bytes_not_paths_and_checks_them(zoo24, minari_dir, tmp_path):
    """What a batch task receives holds no path of the driver's zoo; a shipped file or a dataset
    that differs from the driver's is refused before anything is scored."""
    from eval_harness.ray_batch import evaluate_shipped, task_payload

    reg = jz.Registry(zoo24)
    pid = f"bc/{DISCRETE}/seed-1"
    payload = task_payload(reg, pid, {})
    blob = pickle.dumps(payload)
    assert str(zoo24).encode() not in blob and str(zoo24.parent).encode() not in blob
    assert set(payload["files"]) == {"model.safetensors", "config.json", "provenance.json", "README.md"}
    out = evaluate_shipped(payload, QUICK.to_dict(), None, True)
    assert out["row"]["policy_id"] == pid and out["log"][:5] == b"\x89MCAP"
    tampered = {**payload, "files": {**payload["files"],
                                     "model.safetensors": payload["files"]["model.safetensors"][:-1] + b"\x01"}}
    with pytest.raises(IntegrityError, match="model.safetensors"):
        evaluate_shipped(tampered, QUICK.to_dict(), None, False)
    other = {**payload, "dataset_sha256": "0" * 64}
    with pytest.raises(IntegrityError, match=f"dataset {DISCRETE}"):
        evaluate_shipped(other, QUICK.to_dict(), None, False)


def test_a_task_result_for_another_key_is_not_recorded():
    """The driver checks what a task returns against what it asked for."""
    from eval_harness.ray_batch import _accepted

    row = {"policy_id": f"bc/{DISCRETE}/seed-0", "protocol_id": QUICK.id}
    assert _accepted(f"bc/{DISCRETE}/seed-0", QUICK, {"row": row}).error is None
    assert "not 'bc/" in _accepted(f"bc/{DISCRETE}/seed-1", QUICK, {"row": row}).error
    other = {**row, "protocol_id": "p-0000"}
    assert _accepted(f"bc/{DISCRETE}/seed-0", QUICK, {"row": other}).error
    assert _accepted(f"bc/{DISCRETE}/seed-0", QUICK, None).error
    assert _accepted(f"bc/{DISCRETE}/seed-0", QUICK, {"row": row, "log": "text"}).error


@pytest.mark.parametrize("args,expect", [
    (["--executor", "dask"], ["invalid executor 'dask'", "'local', 'ray'"]),
    (["--executor", "ray", "--ray-address", "not an address"],
     ["invalid ray-address 'not an address'", "'auto'", "'<host>:<port>'"]),
    (["--executor", "ray", "--ray-address", "127.0.0.1:99999"], ["invalid ray-address", "65535"]),
    (["--executor", "ray", "--ray-address", "127.0.0.1:1"], ["nothing answers at 127.0.0.1:1"]),
    (["--ray-address", "127.0.0.1:1"], ["needs executor 'ray'"]),
    (["--executor", "ray", "--device", "cuda"], ["invalid device 'cuda'", "--gpus-per-task"]),
    (["--executor", "ray", "--cpus-per-task", "0"], ["invalid cpus-per-task 0.0"]),
])
def test_bad_executor_options_are_one_line_exit_2(tmp_path, args, expect):
    zoo = tmp_path / "zoo"
    r = subprocess.run([str(BIN / "jumpstart-eval"), "batch", "--zoo", str(zoo), *args],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    for text in expect:
        assert text in r.stderr, r.stderr
    assert not zoo.exists()


def test_bad_ray_address_for_a_sweep_is_refused_before_anything(minari_dir, tmp_path):
    from jumpstart_zoo.train.sweep import sweep

    storage = tmp_path / "s.db"
    for address in ("127.0.0.1:1", "::nope", "ray://"):
        with pytest.raises(InvalidOption, match="ray-address"):
            sweep("bc", CONTINUOUS, trials=1, storage=f"sqlite:///{storage}", zoo=tmp_path / "z",
                  executor="ray", ray_address=address)
    assert not (tmp_path / "z").exists() and not storage.exists()
    r = subprocess.run([str(BIN / "jumpstart-zoo"), "sweep", "-a", "bc", "-d", CONTINUOUS,
                        "--executor", "ray", "--ray-address", "localhost:1", "--zoo",
                        str(tmp_path / "z")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "nothing answers at localhost:1" in r.stderr and "'auto'" in r.stderr
