"""Optuna sweeps: TPE/random, stored in SQLite, resumable after a kill, failures recorded."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from conftest import CONTINUOUS, DISCRETE

import jumpstart_zoo as jz
from eval_harness import Protocol, save_protocol
from jumpstart_zoo.train.sweep import sweep


@pytest.fixture
def quick_protocol(tmp_path):
    return str(save_protocol(Protocol(episodes=3, num_envs=3, name="quick"), tmp_path / "quick.json"))


def _trials(storage, name):
    return optuna.load_study(study_name=name, storage=storage).get_trials(deepcopy=False)


def test_sweep_publishes_every_trial_with_its_number(minari_dir, tmp_path, quick_protocol):
    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    report = sweep("iql", CONTINUOUS, trials=3, search="random", storage=storage, steps=2,
                   d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol, zoo=zoo, progress=False)
    assert report.completed == [0, 1, 2] and not report.failed
    df = jz.list_policies(zoo=zoo, columns=["policy_id", "trial", "search", "normalized_score",
                                            "hp.iql.expectile"])
    assert sorted(df["trial"]) == [0, 1, 2] and set(df["search"]) == {"random"}
    assert df["hp.iql.expectile"].between(0.5, 0.9).all() and df["hp.iql.expectile"].nunique() == 3
    trials = _trials(storage, report.study_name)
    assert [t.value for t in trials] == [float(df.set_index("trial").loc[t.number, "normalized_score"]) for t in trials]
    assert report.best[0] == f"iql/{CONTINUOUS}/trial-{max(trials, key=lambda t: t.value).number}"
    again = sweep("iql", CONTINUOUS, trials=4, search="random", storage=storage, steps=2,
                  d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol, zoo=zoo, progress=False)
    assert again.completed == [3] and len(jz.list_policies(zoo=zoo)) == 4


def test_killed_sweep_resumes_without_duplicates_or_losses(minari_dir, tmp_path, quick_protocol):
    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    code = (f"from jumpstart_zoo.train.sweep import sweep; sweep('bc', {CONTINUOUS!r}, trials=6, "
            f"search='tpe', storage={storage!r}, steps=150, d3rlpy_kwargs={{'batch_size': 8}}, "
            f"protocol={quick_protocol!r}, zoo={str(zoo)!r}, progress=False)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    name = f"bc/{CONTINUOUS}/tpe"
    while time.time() < deadline and proc.poll() is None:
        try:
            states = [t.state for t in _trials(storage, name)]
        except Exception:
            states = []
        if states.count(optuna.trial.TrialState.COMPLETE) >= 1 and states[-1] == optuna.trial.TrialState.RUNNING:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = _trials(storage, name)
    assert any(t.state == optuna.trial.TrialState.RUNNING for t in before), "kill missed a running trial"
    report = sweep("bc", CONTINUOUS, trials=6, search="tpe", storage=storage, steps=150,
                   d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol, zoo=zoo, progress=False)
    assert report.recovered
    trials = _trials(storage, name)
    finished = [t for t in trials if t.state.is_finished()]
    assert len(finished) == 6 and len({t.number for t in trials}) == len(trials)
    complete = sorted(t.number for t in trials if t.state == optuna.trial.TrialState.COMPLETE)
    published = jz.list_policies(zoo=zoo)
    assert sorted(published["trial"].astype(int)) == complete  # every completed trial, once


def test_failed_trial_is_recorded_and_the_sweep_goes_on(minari_dir, tmp_path, quick_protocol, monkeypatch):
    import jumpstart_zoo.train.pipeline as pipeline

    real = pipeline.train_and_publish
    calls = []

    def flaky(*a, **k):
        calls.append(k["trial"])
        if k["trial"] == 1:
            raise pipeline.TrainingDiverged("loss became nan")
        return real(*a, **k)

    monkeypatch.setattr(pipeline, "train_and_publish", flaky)
    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    report = sweep("cql", DISCRETE, trials=3, search="random", storage=storage, steps=2,
                   d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol, zoo=zoo, progress=False)
    assert report.completed == [0, 2] and [n for n, _ in report.failed] == [1]
    failed = jz.list_policies(zoo=zoo, columns=["policy_id", "status"])
    assert len(failed) == 2  # list shows published policies only
    reg = jz.Registry(zoo)
    rows = reg.manifest().to_pylist()
    [bad] = [r for r in rows if r["status"] == "failed"]
    assert bad["policy_id"] == f"cql/{DISCRETE}/trial-1" and "nan" in bad["failure"]
    with pytest.raises(jz.PolicyNotFound, match="failed"):
        jz.load(f"cql/{DISCRETE}/trial-1", zoo=zoo)
    t1 = [t for t in _trials(storage, report.study_name) if t.number == 1][0]
    assert t1.state == optuna.trial.TrialState.FAIL and "nan" in t1.user_attrs["failure"]


def test_bad_sweep_input(minari_dir, tmp_path):
    from jumpstart_zoo.errors import InvalidOption, UnknownAlgorithm

    with pytest.raises(UnknownAlgorithm):
        sweep("iql", DISCRETE, trials=2, storage=f"sqlite:///{tmp_path / 's.db'}", zoo=tmp_path / "z")
    with pytest.raises(InvalidOption, match="invalid search .grid."):
        sweep("iql", CONTINUOUS, trials=2, search="grid", storage=f"sqlite:///{tmp_path / 's.db'}")
    assert not (tmp_path / "z").exists()
    r = subprocess.run([str(Path(sys.executable).with_name("jumpstart-zoo")), "sweep", "-a", "iql", "-d", CONTINUOUS,
                        "--executor", "dask"], capture_output=True, text=True)
    assert r.returncode == 2 and "invalid executor 'dask'" in r.stderr and "'ray'" in r.stderr


@pytest.mark.slow
def test_ray_executor_shares_the_study_and_records_failures(minari_dir, tmp_path, quick_protocol):
    """Ray Tune + OptunaSearch on a local Ray with 2 CPUs: same study, numbering and manifest as
    the local executor; a trial that crashes in its worker is FAIL in the study and failed in the
    zoo, and the other trials still publish."""
    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    name = f"bc/{CONTINUOUS}/random"
    study = optuna.create_study(study_name=name, storage=storage, direction="maximize")
    # An enqueued configuration outside the search space: the worker's validation rejects it.
    study.enqueue_trial({"learning_rate": 5.0}, skip_if_exists=False)
    report = sweep("bc", CONTINUOUS, trials=3, search="random", storage=storage, steps=20,
                   d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol, zoo=zoo, progress=False,
                   executor="ray", ray_num_cpus=2)
    assert report.completed == [1, 2] and [n for n, _ in report.failed] == [0]
    trials = {t.number: t for t in _trials(storage, name)}
    assert trials[0].state == optuna.trial.TrialState.FAIL
    assert "learning_rate" in trials[0].user_attrs["failure"]
    rows = {r["trial"]: r for r in jz.Registry(zoo).manifest().to_pylist()}
    assert rows[0]["status"] == "failed" and "learning_rate" in rows[0]["failure"]
    for n in (1, 2):
        assert rows[n]["status"] != "failed" and trials[n].value == pytest.approx(rows[n]["normalized_score"])
    # The local executor continues the same study with the next number.
    again = sweep("bc", CONTINUOUS, trials=4, search="random", storage=storage, steps=20,
                  d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol, zoo=zoo, progress=False)
    assert again.completed == [3]


def test_a_second_study_never_takes_over_published_trial_ids(minari_dir, tmp_path, quick_protocol, run_dirs):
    """Random then TPE on one algorithm/dataset: both would number from trial-0. The second is
    refused before it trains anything; the first study's rows and bytes are untouched; the
    manifest records which study each trial came from."""
    from conftest import tree_snapshot

    from jumpstart_zoo.errors import PolicyExists
    from jumpstart_zoo.registry.publish import record_failed_run
    from jumpstart_zoo.train.sweep import study_key

    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    kw = dict(storage=storage, steps=2, d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol,
              zoo=zoo, progress=False)
    first = sweep("bc", CONTINUOUS, trials=1, search="random", **kw)
    row = jz.info(f"bc/{CONTINUOUS}/trial-0", zoo=zoo).row
    assert row["study"] == study_key(first.study_name, storage) and row["search"] == "random"
    before = tree_snapshot(zoo)
    with pytest.raises(PolicyExists, match="taken by 'bc/demo-invertedpendulum-expert/random@"):
        sweep("bc", CONTINUOUS, trials=1, search="tpe", **kw)
    assert tree_snapshot(zoo) == before
    assert not _trials(storage, f"bc/{CONTINUOUS}/tpe")  # nothing was trained or asked
    # resuming the same study continues its numbering
    again = sweep("bc", CONTINUOUS, trials=2, search="random", **kw)
    assert again.completed == [1]
    # a failed run never replaces a published one, and a study never replaces another's row
    with pytest.raises(PolicyExists, match="does not replace a published policy"):
        record_failed_run(zoo, f"bc/{CONTINUOUS}/trial-0", hyperparameters={}, reason="x",
                          trial=0, study="other@000000000000")
    record_failed_run(zoo, f"bc/{CONTINUOUS}/trial-7", hyperparameters={}, reason="x", trial=7,
                      study="mine@000000000000")
    with pytest.raises(PolicyExists, match="recorded by study 'mine@000000000000'"):
        record_failed_run(zoo, f"bc/{CONTINUOUS}/trial-7", hyperparameters={}, reason="y",
                          trial=7, study="other@000000000000")


def test_a_zoo_from_before_the_study_column_is_resumed_by_its_default_study(minari_dir, tmp_path, quick_protocol):
    """Older zoos have no ``study``: the default-named sweep of the same search adopts its rows."""
    import pyarrow as pa
    from manifest_forge import forge, zoo_rows

    from jumpstart_zoo.errors import PolicyExists

    storage = f"sqlite:///{tmp_path / 's.db'}"
    zoo = tmp_path / "zoo"
    kw = dict(storage=storage, steps=2, d3rlpy_kwargs={"batch_size": 8}, protocol=quick_protocol,
              zoo=zoo, progress=False)
    sweep("bc", CONTINUOUS, trials=1, search="random", **kw)
    table = zoo_rows(zoo)
    field = table.schema.field("study")
    table = table.set_column(table.column_names.index("study"), field, pa.nulls(table.num_rows, pa.string()))
    forge(zoo, table)  # as an older version wrote it
    again = sweep("bc", CONTINUOUS, trials=2, search="random", **kw)
    assert again.completed == [1]
    with pytest.raises(PolicyExists, match="a run with no recorded study"):
        sweep("bc", CONTINUOUS, trials=1, search="random", study_name="custom", **kw)
