"""A dataset's stored env spec is data: crafted specs are refused before any env (or code) runs.

Each test edits the tiny demo dataset's real ``metadata.json`` the way an attacker would, runs
the public API (and the CLI), and checks the typed error, that the planted command never ran,
and that the zoo, the home folder and the working directory are unchanged.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import CONTINUOUS, leaves_unchanged, stored_spec_edited

import jumpstart_zoo as jz
from eval_harness import Protocol, evaluate
from eval_harness.envs import env_info
from eval_harness.errors import UnsafeEnvSpecError
from eval_harness.spec_allowlist import sanitize_spec
from jumpstart_zoo.errors import DatasetError

PENDULUM = "jumpstart-demo/invertedpendulum/expert-v0"
EVAL_EXE = str(Path(sys.executable).with_name("jumpstart-eval"))


def crafted(minari_dir, edit, key="env_spec"):
    """Rewrite the pendulum dataset's stored spec with ``edit(spec_doc)``, restore afterwards."""
    return stored_spec_edited(minari_dir, PENDULUM, edit, key)


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", CONTINUOUS)]], zoo=z)
    return z


def _pwn(marker: Path):
    return {"command": f"touch {marker}"}


def _entry_point(marker):
    def edit(d):
        d["entry_point"] = "os:system"
        d["kwargs"] = _pwn(marker)
    return edit


def _wrapper(marker):
    def edit(d):
        d["additional_wrappers"] = [{"name": "Pwn", "entry_point": "os:system", "kwargs": _pwn(marker)}]
    return edit


def _allowed_name_other_entry(marker):
    def edit(d):
        d["additional_wrappers"] = [{"name": "FlattenObservation", "entry_point": "os:system",
                                     "kwargs": {}}]
    return edit


def _unknown_kwarg(marker):
    def edit(d):
        d["kwargs"] = {"xml_file": "/etc/passwd"}
    return edit


def _vector_entry(marker):
    def edit(d):
        d["vector_entry_point"] = "os:system"
    return edit


def _huge_limit(marker):
    def edit(d):
        d["max_episode_steps"] = 10**12
    return edit


def _unknown_field(marker):
    def edit(d):
        d["wrapper_hook"] = "os:system"
    return edit


CASES = [
    (_entry_point, "entry_point", UnsafeEnvSpecError),
    (_wrapper, r"additional_wrappers\[0\]\.name", UnsafeEnvSpecError),
    (_allowed_name_other_entry, r"additional_wrappers\[0\]\.entry_point", UnsafeEnvSpecError),
    (_unknown_kwarg, "kwargs.xml_file", UnsafeEnvSpecError),
    (_vector_entry, "vector_entry_point", UnsafeEnvSpecError),
    (_huge_limit, "max_episode_steps", UnsafeEnvSpecError),
    (_unknown_field, "wrapper_hook", DatasetError),  # Minari itself refuses to parse it
]


@pytest.mark.parametrize(("make_edit", "field", "error"), CASES,
                         ids=[c[1].replace("\\", "") for c in CASES])
def test_crafted_spec_is_refused_and_runs_nothing(make_edit, field, error, zoo, minari_dir,
                                                  tmp_path):
    marker = tmp_path / "pwned"
    with crafted(minari_dir, make_edit(marker)), leaves_unchanged(zoo) as cwd:
        with pytest.raises(error, match=field):
            evaluate(f"bc/{CONTINUOUS}/seed-0", Protocol(episodes=1), zoo=zoo, progress=False,
                     mcap_path=cwd / "out.mcap")
    assert not marker.exists()


def test_eval_env_spec_is_checked_too(zoo, minari_dir, tmp_path):
    marker = tmp_path / "pwned"
    with crafted(minari_dir, _entry_point(marker), key="eval_env_spec"):
        env_info(CONTINUOUS, Protocol())  # the collection spec is untouched
        with leaves_unchanged(zoo), pytest.raises(UnsafeEnvSpecError,
                                                  match="eval_env_spec.*entry_point"):
            env_info(CONTINUOUS, Protocol(env="eval"))
    assert not marker.exists()


def test_cli_refuses_in_one_line_exit_2(zoo, minari_dir, tmp_path):
    import os

    marker = tmp_path / "pwned"
    cwd = tmp_path / "cli_cwd"
    cwd.mkdir()
    with crafted(minari_dir, _entry_point(marker)), leaves_unchanged(zoo, cwd):
        r = subprocess.run([EVAL_EXE, "run", f"bc/{CONTINUOUS}/seed-0", "--zoo", str(zoo),
                            "--episodes", "1", "--mcap", "out.mcap"], capture_output=True,
                           text=True, timeout=300, cwd=cwd, env=dict(os.environ))
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "entry_point" in r.stderr and not marker.exists() and not list(cwd.iterdir())


def test_allowed_fields_apply_and_defaults_pass():
    """The maze domain may vary its map and task flags; values are validated; defaults pass."""
    import gymnasium as gym

    from jumpstart_zoo.env_packages import register_env_packages

    register_env_packages()
    stored = json.loads(gym.spec("PointMaze_UMaze-v3").to_json())
    stored["kwargs"].update(continuing_task=True, reset_target=False,
                            maze_map=[[1, 1, 1], [1, "g", 1], [1, "r", 1], [1, 1, 1]])
    stored["max_episode_steps"] = 1_000_000
    doc = sanitize_spec(stored, "PointMaze_UMaze-v3", "PointMaze")
    assert doc["kwargs"]["continuing_task"] is True and doc["kwargs"]["maze_map"][1][1] == "g"
    assert doc["max_episode_steps"] == 1_000_000
    assert doc["entry_point"] == gym.spec("PointMaze_UMaze-v3").entry_point
    bad = dict(stored, kwargs={**stored["kwargs"], "maze_map": [[1, "x"]]})
    with leaves_unchanged(), pytest.raises(UnsafeEnvSpecError, match="kwargs.maze_map"):
        sanitize_spec(bad, "PointMaze_UMaze-v3", "PointMaze")
    pendulum = json.loads(gym.spec("InvertedPendulum-v5").to_json())
    pendulum["kwargs"]["continuing_task"] = True
    with leaves_unchanged(), pytest.raises(UnsafeEnvSpecError, match="kwargs.continuing_task"):
        sanitize_spec(pendulum, "InvertedPendulum-v5", "MuJoCo")  # not a MuJoCo kwarg
    atari = json.loads(gym.spec("ALE/Breakout-v5").to_json())
    atari["kwargs"]["repeat_action_probability"] = 2.0
    with leaves_unchanged(), pytest.raises(UnsafeEnvSpecError, match="repeat_action_probability"):
        sanitize_spec(atari, "ALE/Breakout-v5", "Atari")
    atari["kwargs"].update(repeat_action_probability=0.0, game="pong")
    with leaves_unchanged(), pytest.raises(UnsafeEnvSpecError, match="kwargs.game"):
        sanitize_spec(atari, "ALE/Breakout-v5", "Atari")
