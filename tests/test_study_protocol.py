"""Issue 12 §2: evaluation the way the study scored it (``jumpstart-study``), the study's own
biased selection (``jumpstart-study-legacy``), Atari spec fills, Minari's score in its own env,
the references cache key, and recorded vs installed library versions."""

from __future__ import annotations

import csv
import json
import logging
import math
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from conftest import ATARI, CONTINUOUS, DISCRETE, ROOT, record_d4rl_pointmaze, stored_spec_edited

import jumpstart_zoo as jz
from eval_harness import AuditError, Protocol, ProtocolError, evaluate, load_protocol
from eval_harness.audit import audit
from eval_harness.envs import _registered_id, env_info
from eval_harness.protocol import LEGACY_STUDY_PROTOCOL, STUDY_PROTOCOL
from eval_harness.runner import run_episodes
from jumpstart_zoo import catalog
from jumpstart_zoo.preprocessing import Identity

PID = f"bc/{DISCRETE}/seed-0"
EVAL_EXE = str(Path(sys.executable).with_name("jumpstart-eval"))


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", DISCRETE)], run_dirs[("bc", CONTINUOUS)]], zoo=z)
    return z


@pytest.fixture(autouse=True)
def _fresh_warnings(monkeypatch):
    import eval_harness.requirements as req

    monkeypatch.setattr(req, "_WARNED", set())


# ---------------------------------------------------------------- a tiny env of chosen lengths

class _Lengths(gym.Env):
    """Reward 1 per step; episode ``i`` (reset seed ``base + i``) lasts ``LENGTHS[i]`` steps."""

    LENGTHS: list[int] = []
    BASE = 0
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.left = self.LENGTHS[seed - self.BASE]
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.left -= 1
        return np.zeros(1, np.float32), 1.0, self.left == 0, False, {}


def _run(lengths, *, episodes, num_envs, selection, base=0):
    _Lengths.LENGTHS, _Lengths.BASE = lengths, base
    return run_episodes(lambda b, r: np.zeros(len(b), np.int64), lambda m: None, _Lengths,
                        Identity(), episodes=episodes, seed=base, num_envs=num_envs,
                        selection=selection)


def _study_rule(lengths, n_trials, n_envs):
    """The study's loop (evaluate_qlearning_vectorized + RecoveredVectorEnv), written out: all
    envs step, a finished env is reset at once with the next episode, finished episodes are
    appended in env order, and the first ``n_trials`` are kept."""
    slot = list(range(n_envs))
    left = [lengths[i] for i in slot]
    nxt, done = n_envs, []
    while len(done) < n_trials:
        for k in range(n_envs):
            left[k] -= 1
            if left[k] == 0:
                done.append(slot[k])
                slot[k], nxt = nxt, nxt + 1
                left[k] = lengths[slot[k]]
    return done[:n_trials]


# ------------------------------------------------------------------ 1. the study's protocol

def test_shipped_study_protocol_is_the_studys_settings_as_data():
    p = load_protocol("jumpstart-study")
    assert p == STUDY_PROTOCOL and p.name == "jumpstart-study"
    assert (p.episodes, p.num_envs, p.seed, p.env) == (100, 10, 0, "collection")
    assert p.episode_selection == "seeded-fixed" and p.deterministic
    assert p.time_limits == {"PointMaze": 10_000} and p.max_episode_steps is None
    with open(ROOT / "manifests/reference/study_expert_overrides.csv") as f:
        rows = {r["minari_id"]: float(r["expert_return"]) for r in csv.DictReader(f)}
    assert p.expert_overrides == rows and len(rows) == 8
    assert p.library_versions == {"gymnasium": "1.2.0", "gymnasium-robotics": "1.4.2",
                                  "ale-py": "0.9.0", "torch": "2.11.0"}
    doc = json.loads((ROOT / "manifests/protocols/jumpstart-study.json").read_text())
    assert doc["time_limits"] == {"PointMaze": 10_000} and doc["id"] == p.id
    # the older protocols keep their ids: new fields at their defaults are not hashed
    assert load_protocol("demo").id == "p-227e604c316a" and Protocol().id == Protocol(time_limits={}).id


def test_pointmaze_gets_10000_steps_under_the_study_others_keep_their_own(tmp_path, monkeypatch,
                                                                          minari_dir):
    assert env_info(CONTINUOUS, STUDY_PROTOCOL).max_episode_steps == 60  # MuJoCo: its own
    record_d4rl_pointmaze(tmp_path, monkeypatch, steps=5)
    assert env_info("pointmaze-umaze", STUDY_PROTOCOL).max_episode_steps == 10_000
    assert env_info("pointmaze-umaze", LEGACY_STUDY_PROTOCOL).max_episode_steps == 10_000
    assert env_info("pointmaze-umaze", Protocol()).max_episode_steps == 300  # the recipe's
    # an explicit max_episode_steps still wins over the family's limit
    assert env_info("pointmaze-umaze", Protocol(time_limits={"PointMaze": 10_000},
                                                max_episode_steps=7)).max_episode_steps == 7


def test_seeded_fixed_has_no_first_to_finish_bias():
    """Episode 0 is long (8 steps) and others short: seeded-fixed still counts episode 0 and
    exactly episodes 0..2, whatever num_envs; first-to-finish drops it for short ones."""
    lengths = [8, 2, 3, 2, 2, 2, 2, 2]
    for n in (1, 2, 3):
        fixed = _run(lengths, episodes=3, num_envs=n, selection="seeded-fixed")
        assert [e.index for e in fixed.episodes] == [0, 1, 2] and fixed.discarded == []
        assert [e.episode_return for e in fixed.episodes] == [8.0, 2.0, 3.0]
    biased = _run(lengths, episodes=3, num_envs=2, selection="first-to-finish")
    assert np.mean([e.episode_return for e in biased.episodes]) < 13 / 3


def test_expert_override_is_used_and_labelled(zoo, minari_dir, tmp_path):
    minari_id = catalog.get(DISCRETE).minari_id
    plain = evaluate(PID, Protocol(episodes=2, num_envs=2), zoo=zoo, progress=False)
    assert plain.expert_reference == "dataset_mean"
    proto = Protocol(episodes=2, num_envs=2, expert_overrides={minari_id: 500.0})
    log = tmp_path / "override.mcap"
    r = evaluate(PID, proto, zoo=zoo, progress=False, mcap_path=log)
    assert r.expert_reference == "override" and r.r_expert == 500.0 and r.returns == plain.returns
    assert r.normalized_score == pytest.approx((r.return_mean - r.r_random) / (500.0 - r.r_random))
    assert r.evaluation_doc()["expert_reference"] == "override"
    refs = json.loads(__import__("eval_harness.mcap_log", fromlist=["read_log"]).read_log(log)
                      .evaluation["references"])
    assert refs["expert_reference"] == "override" and refs["r_expert_dataset_mean"] == plain.r_expert
    assert audit(log, replay=True, zoo=zoo).replayed


def test_the_demo_medium_data_is_scored_against_its_expert_siblings_mean(minari_dir, tmp_path):
    """``demo-invertedpendulum-medium``'s own mean return is a noisy controller's: R_expert is its
    expert sibling's mean, named with its content hash in the log's references, replayed by the
    audit; a protocol's override still wins."""
    from conftest import MEDIUM

    from eval_harness.mcap_log import read_log
    from jumpstart_zoo.datasets.minari_io import content_sha256, episode_returns, load_dataset
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    zoo = tmp_path / "zoo"
    run = export_run(train("bc", MEDIUM, n_steps=3, seed=0, d3rlpy_kwargs={"batch_size": 8}), tmp_path / "run")
    (pid,) = jz.publish(run, zoo=zoo)
    expert, medium = load_dataset(CONTINUOUS), load_dataset(MEDIUM)
    log = tmp_path / "medium.mcap"
    r = evaluate(pid, Protocol(episodes=2, num_envs=2), zoo=zoo, progress=False, mcap_path=log)
    assert r.expert_reference == "expert_sibling"
    assert r.r_expert == pytest.approx(float(np.mean(episode_returns(expert))))
    assert r.r_expert != pytest.approx(float(np.mean(episode_returns(medium))))
    refs = json.loads(read_log(log).evaluation["references"])
    assert refs["expert_dataset"] == CONTINUOUS and refs["expert_dataset_sha256"] == content_sha256(expert)
    assert refs["r_expert_dataset_mean"] == pytest.approx(float(np.mean(episode_returns(medium))))
    assert audit(log, replay=True, zoo=zoo).replayed
    proto = Protocol(episodes=2, num_envs=2, expert_overrides={catalog.get(MEDIUM).minari_id: 500.0})
    over = evaluate(pid, proto, zoo=zoo, progress=False)
    assert over.expert_reference == "override" and over.r_expert == 500.0


@pytest.mark.parametrize("doc, match", [
    ("[1, 2]", "not an expert-references document"),
    ('{"schema_version": 1, "siblings": {"demo-invertedpendulum-medium": {"expert_dataset": "nope"}}}',
     "'nope' is not a catalog dataset"),
    ('{"schema_version": 1, "siblings": {"demo-invertedpendulum-medium": {}}}', "names no expert_dataset"),
    ('{"schema_version": 2, "siblings": {}}', "schema_version 1"),
])
def test_a_crafted_expert_references_file_is_one_dataset_error(tmp_path, monkeypatch, doc, match):
    import shutil

    from eval_harness.references import expert_sibling
    from jumpstart_zoo.errors import DatasetError

    manifests = tmp_path / "manifests"
    shutil.copytree(ROOT / "manifests", manifests)
    (manifests / "expert_references.json").write_text(doc)
    monkeypatch.setenv("JUMPSTART_ZOO_MANIFESTS", str(manifests))
    with pytest.raises(DatasetError, match=match):
        expert_sibling("demo-invertedpendulum-medium")
    (manifests / "expert_references.json").write_bytes(b" " * (1024**2 + 1))
    with pytest.raises(DatasetError, match="at most"):
        expert_sibling("demo-invertedpendulum-medium")


@pytest.mark.parametrize("fields,field,choices", [
    ({"episode_selection": "first"}, "episode_selection", "'seeded-fixed', 'first-to-finish'"),
    ({"seed": None}, "seed", "null, unseeded, only with episode_selection 'first-to-finish'"),
    ({"seed": -1, "episode_selection": "first-to-finish"}, "seed", "or null"),
    ({"time_limits": {"Pointmaze": 10}}, "time_limits.Pointmaze", "Adroit, AntMaze, Atari"),
    ({"time_limits": {"PointMaze": 0}}, "time_limits.PointMaze", "a positive integer"),
    ({"time_limits": {"PointMaze": True}}, "time_limits.PointMaze", "a positive integer"),
    ({"time_limits": [10_000]}, "time_limits", "a JSON object of an env family"),
    ({"expert_overrides": {"D4RL/pointmaze/umaze-v2": "131"}}, "expert_overrides.D4RL/pointmaze/umaze-v2",
     "a finite number"),
    ({"expert_overrides": {"D4RL/pointmaze/umaze-v2": math.inf}}, "expert_overrides", "a finite number"),
    ({"expert_overrides": {"umaze": 1.0}}, "expert_overrides.umaze", "a Minari dataset id"),
    ({"library_versions": {"gym": "1.0"}}, "library_versions.gym", "gymnasium, gymnasium-robotics"),
    ({"library_versions": {"gymnasium": 1.2}}, "library_versions.gymnasium", "a version string"),
    ({"max_episode_steps": 10**9}, "max_episode_steps", "up to 10000000"),
    ({"num_envs_by_algorithm": {"DT": 1}}, "num_envs_by_algorithm.DT", "bc, bcp, bcq"),
    ({"num_envs_by_algorithm": {"dt": 0}}, "num_envs_by_algorithm.dt", "a positive integer"),
])
def test_bad_protocol_fields_are_one_typed_error_naming_field_and_choices(tmp_path, fields, field,
                                                                         choices):
    with pytest.raises(ProtocolError, match=rf"field '{field}.*expected .*") as ei:
        Protocol(**fields)
    assert choices in str(ei.value)
    doc = {**STUDY_PROTOCOL.to_dict(), **fields}
    doc.pop("id")
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ProtocolError, match=f"field '{field.split('.')[0]}"):
        load_protocol(path)


def test_unknown_protocol_key_names_the_valid_ones_and_the_cli_exits_2(tmp_path):
    doc = {**STUDY_PROTOCOL.to_dict(), "selection": "first-to-finish"}
    path = tmp_path / "p.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ProtocolError, match=r"'selection'.*episode_selection.*time_limits"):
        load_protocol(path)
    r = subprocess.run([EVAL_EXE, "run", PID, "--protocol", str(path)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "selection" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------ 2. Atari spec fills

def test_atari_recipe_fills_only_what_the_dataset_did_not_record(minari_dir, caplog):
    caplog.set_level(logging.WARNING, logger="eval_harness")
    info = env_info(ATARI, Protocol())  # the demo data records everything
    kwargs = json.loads(info.spec_json)["kwargs"]
    assert kwargs["repeat_action_probability"] == 0.0 and kwargs["frameskip"] == 4
    assert info.max_episode_steps == 40 and info.spec_fills == []  # stored 40 kept, not 27000

    def recorded_other(d):
        d["kwargs"].update(repeat_action_probability=0.1, frameskip=5)
    with stored_spec_edited(minari_dir, catalog.get(ATARI).minari_id, recorded_other):
        kwargs = json.loads(env_info(ATARI, Protocol()).spec_json)["kwargs"]
        assert kwargs["repeat_action_probability"] == 0.1 and kwargs["frameskip"] == 5  # never overwritten
    assert not caplog.records

    def silent(d):
        del d["kwargs"]["repeat_action_probability"], d["kwargs"]["frameskip"]
        d["max_episode_steps"] = None
    with stored_spec_edited(minari_dir, catalog.get(ATARI).minari_id, silent):
        info = env_info(ATARI, Protocol())
        env_info(ATARI, Protocol())  # warned once per process
        kwargs = json.loads(info.spec_json)["kwargs"]
        assert kwargs["repeat_action_probability"] == 0.0 and kwargs["frameskip"] == 4  # 4: registered
        assert info.max_episode_steps == 27_000
        assert info.spec_fills == [
            {"field": "kwargs.repeat_action_probability", "value": 0.0, "registered_default": 0.25},
            {"field": "max_episode_steps", "value": 27_000, "registered_default": None}]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and all("\n" not in m for m in lines)
    assert "does not record kwargs.repeat_action_probability; filled with 0.0" in lines[0]
    assert "registered default 0.25" in lines[0]


# ------------------------------------------------------------ 3. the study's biased selection

def test_shipped_legacy_protocol_is_the_studys_selection():
    p = load_protocol("jumpstart-study-legacy")
    assert p == LEGACY_STUDY_PROTOCOL and p.name == "jumpstart-study-legacy"
    assert p.seed is None and p.episode_selection == "first-to-finish"
    assert (p.episodes, p.num_envs, p.env) == (100, 10, "collection")
    assert p.time_limits == STUDY_PROTOCOL.time_limits
    assert p.expert_overrides == STUDY_PROTOCOL.expert_overrides and p.id != STUDY_PROTOCOL.id
    # the study ran DT on one env (sequential episodes: first-to-finish is then unbiased)
    assert p.num_envs_by_algorithm == {"dt": 1} and p.envs_for("dt") == 1 and p.envs_for("iql") == 10


def test_num_envs_by_algorithm_applies_to_that_algorithm_only(zoo, run_dirs, tmp_path):
    z = tmp_path / "dtzoo"
    jz.publish([run_dirs[("dt", DISCRETE)]], zoo=z)
    proto = Protocol(episodes=3, num_envs=3, seed=2, episode_selection="first-to-finish",
                     num_envs_by_algorithm={"dt": 1})
    dt = evaluate(f"dt/{DISCRETE}/seed-0", proto, zoo=z, progress=False)
    assert dt.episode_ids == [0, 1, 2] and dt.discarded_episodes == []  # one env: in order
    bc = evaluate(PID, proto, zoo=zoo, progress=False)
    assert bc.env_steps >= sum(bc.lengths)  # three envs: discarded episodes stepped too


def test_first_to_finish_keeps_the_first_episodes_to_end_hand_checked():
    """Two envs, episode lengths 8, 2, 3, 2, ...: env 0 runs episode 0 (ends at step 8); env 1
    runs episode 1 (ends at step 2), then 2 (ends at 5), then 3 (ends at 7). The first three to
    finish are 1, 2, 3; episode 0, still running at step 7, is discarded."""
    lengths = [8, 2, 3, 2, 2, 2, 2, 2]
    s = _run(lengths, episodes=3, num_envs=2, selection="first-to-finish")
    assert [e.index for e in s.episodes] == [1, 2, 3]
    assert [e.episode_return for e in s.episodes] == [2.0, 3.0, 2.0]
    assert [e.env_index for e in s.episodes] == [1, 1, 1] and s.discarded == [0]
    assert s.env_steps == 7 + 7  # both envs stepped 7 times, the 14th step ended it
    assert [e.index for e in s.episodes] == _study_rule(lengths, 3, 2)
    # ties within one step go in env order; the episode still running is discarded
    tie = _run([3, 3, 1, 1, 1], episodes=1, num_envs=2, selection="first-to-finish")
    assert [e.index for e in tie.episodes] == [0] and tie.discarded == [1]
    assert _study_rule([3, 3, 1, 1, 1], 1, 2) == [0]
    both = _run([3, 3, 1, 1, 1], episodes=2, num_envs=2, selection="first-to-finish")
    # env 0 finished episode 0 first and started episode 2 in the same step: it is discarded
    assert [e.index for e in both.episodes] == [0, 1] and both.discarded == [2]


def test_first_to_finish_matches_the_studys_loop_on_random_lengths():
    rng = np.random.default_rng(0)
    for _ in range(20):
        lengths = rng.integers(1, 30, size=400).tolist()
        n_envs, n = int(rng.integers(1, 11)), int(rng.integers(1, 40))
        s = _run(lengths, episodes=n, num_envs=n_envs, selection="first-to-finish", base=7)
        assert [e.index for e in s.episodes] == _study_rule(lengths, n, n_envs)
        assert [e.seed for e in s.episodes] == [7 + e.index for e in s.episodes]
        started = {e.index for e in s.episodes} | set(s.discarded)
        assert len(s.discarded) <= n_envs and not set(s.discarded) & {e.index for e in s.episodes}
        assert started == set(range(max(started) + 1))


def test_legacy_evaluation_is_unseeded_recorded_and_replays(zoo, tmp_path):
    proto = Protocol(episodes=5, num_envs=3, seed=None, episode_selection="first-to-finish")
    log = tmp_path / "legacy.mcap"
    r = evaluate(PID, proto, zoo=zoo, progress=False, mcap_path=log)
    assert len(r.returns) == 5 and len(set(r.episode_ids)) == 5
    assert r.seeds == [r.base_seed + i for i in r.episode_ids]
    assert sorted(r.episode_ids + r.discarded_episodes) == list(range(len(r.episode_ids + r.discarded_episodes)))
    doc = r.evaluation_doc()
    assert doc["base_seed"] == r.base_seed and doc["episode_ids"] == r.episode_ids
    other = evaluate(PID, proto, zoo=zoo, progress=False)
    assert other.base_seed != r.base_seed  # drawn afresh: unseeded
    again = evaluate(PID, proto, zoo=zoo, progress=False, base_seed=r.base_seed)
    assert again.returns == r.returns and again.episode_ids == r.episode_ids
    assert audit(log).episodes == 5
    assert audit(log, replay=True, zoo=zoo).replayed


def test_a_forged_first_to_finish_selection_fails_the_audit(zoo, tmp_path):
    from test_mcap_audit import _result_meta, _rewrite

    proto = Protocol(episodes=4, num_envs=3, seed=11, episode_selection="first-to-finish")
    log = tmp_path / "ftf.mcap"
    r = evaluate(PID, proto, zoo=zoo, progress=False, mcap_path=log)
    assert r.base_seed == 11 and audit(log).episodes == 4
    order = list(range(4))[::-1]
    forged = {k: [getattr(r, k)[i] for i in order] for k in ("returns", "lengths", "seeds", "episode_ids")}
    bad = tmp_path / "reordered.mcap"
    _rewrite(log, bad, meta=_result_meta(**forged))
    with pytest.raises(AuditError, match="not the episodes in the order the log records them finishing"):
        audit(bad)
    assert r.discarded_episodes  # 3 envs, 4 episodes: at least two are still running
    bad2 = tmp_path / "no-discard.mcap"
    _rewrite(log, bad2, meta=_result_meta(discarded_episodes=[]))
    with pytest.raises(AuditError, match="logged but not in the result"):
        audit(bad2)


def test_replay_refuses_a_family_time_limit_above_the_envs_and_the_studys(minari_dir):
    from eval_harness.audit import _replay_cost

    log = SimpleNamespace(evaluation={"dataset": CONTINUOUS})
    assert _replay_cost(log, STUDY_PROTOCOL) == [] and _replay_cost(log, LEGACY_STUDY_PROTOCOL) == []
    [problem] = _replay_cost(log, Protocol(time_limits={"MuJoCo": 5_000_000}))
    assert "time_limits.MuJoCo 5000000, over the env's own limit 60" in problem
    assert _replay_cost(log, Protocol(time_limits={"MuJoCo": 50})) == []


# ---------------------------------------------- 4. Minari's score in its env; references cache

def test_minari_score_is_computed_in_the_env_its_references_were_made_for(zoo, minari_dir):
    pid = f"bc/{CONTINUOUS}/seed-0"
    meta = env_info(CONTINUOUS, Protocol()).dataset_meta
    lo, hi = meta["ref_min_score"], meta["ref_max_score"]
    same = evaluate(pid, Protocol(episodes=3, num_envs=3), zoo=zoo, progress=False)
    assert same.minari_score_env == {"spec": "eval_env_spec", "env_id": "InvertedPendulum-v5",
                                     "max_episode_steps": 60, "returns": "this evaluation's",
                                     "return_mean": same.return_mean}
    assert same.minari_normalized_score == pytest.approx((same.return_mean - lo) / (hi - lo))
    short = evaluate(pid, Protocol(episodes=3, num_envs=3, max_episode_steps=5), zoo=zoo, progress=False)
    env = short.minari_score_env
    assert short.env_steps <= 15 and env["max_episode_steps"] == 60
    assert env["returns"] == "a second run of the protocol's episodes"
    assert env["return_mean"] == same.return_mean  # the same episodes, in the eval env
    assert short.minari_normalized_score == pytest.approx((same.return_mean - lo) / (hi - lo))
    assert short.evaluation_doc()["minari_score_env"] == env
    no_refs = evaluate(PID, Protocol(episodes=2, num_envs=2), zoo=zoo, progress=False)
    assert (no_refs.minari_normalized_score is None) == (
        env_info(DISCRETE, Protocol()).dataset_meta.get("ref_max_score") is None)


def test_references_cache_key_holds_the_env_spec_and_library_versions(minari_dir, tmp_path,
                                                                      monkeypatch):
    import dataclasses

    import eval_harness.references as refs
    import jumpstart_zoo.versions as versions
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset

    ds = load_dataset(DISCRETE)
    info = env_info(DISCRETE, Protocol(), ds)
    key = refs.cache_key(info)
    assert key.startswith("jumpstart-demo/cartpole/scripted-v0|collection|60|spec:")
    for pkg in ("gymnasium", "gymnasium-robotics", "ale-py", "minari"):
        assert f"{pkg}={versions.package_version(pkg)}" in key
    other_spec = dataclasses.replace(info, spec_json=info.spec_json.replace('"kwargs": {}', '"kwargs": {"x": 1}'))
    assert other_spec.spec_json != info.spec_json and refs.cache_key(other_spec) != key
    calls = []
    real = refs._random_returns
    monkeypatch.setattr(refs, "_random_returns", lambda i: calls.append(1) or real(i))
    cache = tmp_path / "refs.json"
    refs.get_references(info, ds, content_sha256(ds), cache)
    refs.get_references(info, ds, content_sha256(ds), cache)
    assert len(calls) == 1
    real_version = versions.package_version
    monkeypatch.setattr(versions, "package_version",
                        lambda n: "9.9.9" if n == "gymnasium" else real_version(n))
    assert refs.cache_key(info) != key
    refs.get_references(info, ds, content_sha256(ds), cache)
    assert len(calls) == 2 and len(json.loads(cache.read_text())) == 2


def test_env_version_fallback_sorts_versions_as_numbers():
    for v in (2, 10, 9):
        gym.register(f"JzStudyTest/Fallback-v{v}", entry_point=_Lengths)
    try:
        entry = SimpleNamespace(minari_id="test/fallback-v0")
        env_id, entries = _registered_id({"id": "JzStudyTest/Fallback-v1"}, entry,
                                         Protocol(allow_env_mismatch=True))
        assert env_id == "JzStudyTest/Fallback-v10"
        from eval_harness import EnvMismatchError
        with pytest.raises(EnvMismatchError, match=r"available: JzStudyTest/Fallback-v2, "
                                                   r"JzStudyTest/Fallback-v9, JzStudyTest/Fallback-v10"):
            _registered_id({"id": "JzStudyTest/Fallback-v1"}, entry, Protocol())
    finally:
        for v in (2, 10, 9):
            gym.registry.pop(f"JzStudyTest/Fallback-v{v}")


# ------------------------------------------------------ 5. recorded vs installed versions

def test_requirement_mismatches_are_structured_with_findings():
    from eval_harness.requirements import requirement_mismatches
    from jumpstart_zoo.versions import package_version

    gymnasium, robotics = package_version("gymnasium"), package_version("gymnasium-robotics")
    out = requirement_mismatches([f"gymnasium=={gymnasium}", "minari>=0.1", "gymnasium==0.29.1",
                                  "no-such-package-jz==1.0"],
                                 {"gymnasium-robotics": "1.4.2", "gymnasium": gymnasium}, "PointMaze")
    by = {(m["package"], m["source"]): m for m in out}
    assert set(by) == {("gymnasium", "dataset requirements"),
                       ("no-such-package-jz", "dataset requirements")} | (
        {("gymnasium-robotics", "protocol library_versions")} if robotics != "1.4.2" else set())
    assert by[("gymnasium", "dataset requirements")]["recorded"] == "==0.29.1"
    assert by[("no-such-package-jz", "dataset requirements")]["installed"] is None
    if robotics == "1.3.1":
        finding = by[("gymnasium-robotics", "protocol library_versions")]["finding"]
        assert finding.startswith("PointMaze: dynamics same, rewards same")
    adroit = requirement_mismatches([], {"gymnasium-robotics": "1.4.2"}, "Adroit")
    if robotics == "1.3.1":
        assert "sign error introduced in 1.2.1" in adroit[0]["finding"]


def test_study_protocol_records_version_mismatches_and_warns_once_in_one_line(zoo, caplog):
    from jumpstart_zoo.versions import package_version

    caplog.set_level(logging.WARNING, logger="eval_harness")
    proto = Protocol(episodes=2, num_envs=2, library_versions=STUDY_PROTOCOL.library_versions)
    r = evaluate(PID, proto, zoo=zoo, progress=False)
    evaluate(PID, proto, zoo=zoo, progress=False)
    expected = [{"package": p, "recorded": v, "installed": package_version(p),
                 "source": "protocol library_versions"}
                for p, v in sorted(STUDY_PROTOCOL.library_versions.items()) if package_version(p) != v]
    assert [{k: m[k] for k in ("package", "recorded", "installed", "source")}
            for m in r.requirement_mismatches] == expected
    assert r.to_dict()["requirement_mismatches"] == r.requirement_mismatches
    lines = [rec.getMessage() for rec in caplog.records if "requirement_mismatches" in rec.getMessage()]
    assert len(lines) == (1 if expected else 0) and all("\n" not in m for m in lines)
    if expected:
        assert all(f"{m['package']} {m['installed']} (recorded {m['recorded']}" in lines[0] for m in expected)


def test_version_differences_table_is_well_formed():
    from eval_harness.requirements import version_differences
    from eval_harness.spec_allowlist import DOMAIN_KWARGS

    entries = version_differences()
    assert {e["family"] for e in entries} >= {"MuJoCo", "PointMaze", "AntMaze", "Adroit", "Kitchen", "Atari"}
    for e in entries:
        assert e["family"] in DOMAIN_KWARGS and len(e["versions"]) == 2 and e["sources"]
        assert e["dynamics"] in ("same", "differs", "unknown") and e["rewards"] in ("same", "differs", "unknown")
        assert e["package"] in STUDY_PROTOCOL.library_versions
        assert STUDY_PROTOCOL.library_versions[e["package"]] in e["versions"]
