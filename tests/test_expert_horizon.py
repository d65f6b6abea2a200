"""A data-derived R_expert only scores episodes of the data's own horizon.

The study evaluates PointMaze for 10,000 steps and normalizes with the dataset's mean return,
whose episodes ran under the recorded (shorter) limit: returns over two horizons in one ratio.
We withhold the normalized score instead, say why, log it, and audit it both ways.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import DISCRETE

import jumpstart_zoo as jz
from eval_harness import AuditError, Protocol, evaluate
from eval_harness.audit import audit
from eval_harness.envs import env_info
from eval_harness.errors import ReferencesError
from jumpstart_zoo import catalog

PID = f"bc/{DISCRETE}/seed-0"
POINTMAZE = "demo-pointmaze-umaze"
EVAL_EXE = str(Path(sys.executable).with_name("jumpstart-eval"))


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", DISCRETE)]], zoo=z)
    return z


def test_another_time_limit_withholds_the_score_and_the_log_says_why(zoo, minari_dir, tmp_path):
    assert env_info(DISCRETE, Protocol()).recorded_max_episode_steps == 60  # the fixture's data
    same = evaluate(PID, Protocol(episodes=2, num_envs=2), zoo=zoo, progress=False)
    assert same.normalized_score is not None and same.normalized_score_missing is None
    log = tmp_path / "longer.mcap"
    r = evaluate(PID, Protocol(episodes=2, num_envs=2, max_episode_steps=20), zoo=zoo,
                 progress=False, mcap_path=log)
    assert r.normalized_score is None and r.r_random is not None
    assert "recorded under a 60-step time limit" in r.normalized_score_missing
    assert "up to 20 steps" in r.normalized_score_missing
    assert r.evaluation_doc()["normalized_score_missing"] == r.normalized_score_missing
    refs = json.loads(__import__("eval_harness.mcap_log", fromlist=["read_log"]).read_log(log)
                      .evaluation["references"])
    assert refs["expert_not_comparable"] == r.normalized_score_missing
    assert audit(log).normalized_score is None
    assert audit(log, replay=True, zoo=zoo).replayed
    # an override is the protocol's own R_expert for its horizon: taken as is
    minari_id = catalog.get(DISCRETE).minari_id
    given = evaluate(PID, Protocol(episodes=2, num_envs=2, max_episode_steps=20,
                                   expert_overrides={minari_id: 50.0}), zoo=zoo, progress=False)
    assert given.normalized_score == pytest.approx((given.return_mean - given.r_random)
                                                   / (50.0 - given.r_random))


def test_a_score_claimed_across_horizons_fails_the_audit(zoo, minari_dir, tmp_path):
    from test_mcap_audit import _edit_json, _rewrite

    log = tmp_path / "longer.mcap"
    r = evaluate(PID, Protocol(episodes=2, num_envs=2, max_episode_steps=20), zoo=zoo,
                 progress=False, mcap_path=log)
    score = (r.return_mean - r.r_random) / (r.r_expert - r.r_random)

    def claim(name, record):  # a score beside the logged reason
        if name == "result":
            record["normalized_score"] = json.dumps(score)
        return record

    bad = tmp_path / "claimed.mcap"
    _rewrite(log, bad, meta=claim)
    with pytest.raises(AuditError, match="is claimed but the logged references say R_expert does "
                                         "not apply"):
        audit(bad)

    def hide(name, record):  # the reason dropped too: self-consistent, only the replay sees it
        record = claim(name, record)
        if name == "evaluation":
            _edit_json(record, "references", lambda d: d.update(expert_not_comparable=None))
        return record

    hidden = tmp_path / "hidden.mcap"
    _rewrite(log, hidden, meta=hide)
    audit(hidden)
    with pytest.raises(AuditError, match="references expert_not_comparable") as ei:
        audit(hidden, replay=True, zoo=zoo)
    assert any(p.startswith("normalized_score") for p in ei.value.problems)


def test_the_cli_prints_why_there_is_no_score(zoo, minari_dir, tmp_path):
    from eval_harness.protocol import save_protocol

    proto = save_protocol(Protocol(episodes=2, num_envs=2, max_episode_steps=20), tmp_path / "p.json")
    out = subprocess.run([EVAL_EXE, "run", PID, "--protocol", str(proto), "--zoo", str(zoo)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "normalized —" in out.stdout and "no normalized score: R_expert" in out.stdout


def test_the_importer_learns_it_before_any_random_episode_runs(minari_dir, tmp_path, monkeypatch):
    """The study's protocol runs PointMaze 10,000 steps; demo data recorded under 40 has no
    comparable R_expert: refused at once (no million random steps first)."""
    from eval_harness import references
    from eval_harness.plugin import references_for_import
    from jumpstart_zoo.datasets import demo

    demo.generate(POINTMAZE, n_episodes=2, max_episode_steps=40, seed=0)
    recorded = env_info(POINTMAZE, Protocol()).recorded_max_episode_steps  # 40, unless made before

    def never(*_a, **_k):
        raise AssertionError("random-policy episodes ran")

    monkeypatch.setattr(references, "_random_returns", never)
    with pytest.raises(ReferencesError, match=rf"{recorded}-step time limit; this evaluation's "
                                              r"episodes run up to 10000 steps"):
        references_for_import(POINTMAZE)
