"""Shared fixtures: isolated homes, tiny real Minari datasets, tiny trained runs.

Every test gets its own ``JUMPSTART_ZOO_HOME`` and Hugging Face cache under ``tmp_path``
(autouse). The tiny datasets are generated once per session with Minari's ``DataCollector``
on the real envs and kept in a session folder pointed to by ``MINARI_DATASETS_PATH``.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest_plugins = ["pg_server"]  # a real PostgreSQL server: postgres_server, postgres_url

ROOT = Path(__file__).resolve().parents[1]

#: (algorithm, dataset, d3rlpy kwargs) for every d3rlpy-backed (algorithm, action kind) pair.
CONTINUOUS = "demo-invertedpendulum-expert"
DISCRETE = "demo-cartpole-scripted"
MEDIUM = "demo-invertedpendulum-medium"
ATARI = "demo-atari-breakout"
TINY = {"batch_size": 8}
TINY_DT = {"batch_size": 4, "context_size": 4, "num_layers": 1}
ALGO_CASES = [
    ("bc", CONTINUOUS, TINY), ("bcp", CONTINUOUS, TINY), ("bcq", CONTINUOUS, TINY),
    ("cql", CONTINUOUS, TINY), ("dt", CONTINUOUS, TINY_DT), ("iql", CONTINUOUS, TINY),
    ("rebrac", CONTINUOUS, TINY),
    ("bc", DISCRETE, TINY), ("bcp", DISCRETE, TINY), ("bcq", DISCRETE, TINY),
    ("cql", DISCRETE, TINY), ("dt", DISCRETE, TINY_DT),
]


@pytest.fixture(scope="session")
def minari_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    from jumpstart_zoo.datasets import demo

    demo.generate(CONTINUOUS, n_episodes=4, max_episode_steps=60, seed=0)
    demo.generate(DISCRETE, n_episodes=4, max_episode_steps=60, seed=0)
    demo.generate(MEDIUM, n_episodes=8, max_episode_steps=60, seed=0)
    demo.generate(ATARI, n_episodes=2, max_episode_steps=40, seed=0)
    yield path
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


@pytest.fixture(autouse=True)
def _isolated_homes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> None:
    monkeypatch.setenv("JUMPSTART_ZOO_HOME", str(tmp_path / "zoo_home"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    if "minari_dir" not in request.fixturenames:
        monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)


@pytest.fixture(scope="session")
def trained(minari_dir: Path) -> dict:
    """``{(algorithm, dataset): TrainedRun}`` — every case trained 3 gradient steps."""
    from jumpstart_zoo.train.d3rlpy_run import train

    out = {}
    for algo, ds, kw in ALGO_CASES:
        out[(algo, ds)] = train(algo, ds, n_steps=3, seed=0, d3rlpy_kwargs=dict(kw),
                                train_percentile=50.0 if algo == "bcp" else None)
    return out


@pytest.fixture(scope="session")
def run_dirs(trained: dict, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """``{(algorithm, dataset): run directory}`` exported once per session (read-only use)."""
    from jumpstart_zoo.train.d3rlpy_run import export_run

    base = tmp_path_factory.mktemp("runs")
    return {key: export_run(run, base / f"{key[0]}-{key[1]}") for key, run in trained.items()}


def run_python(code: str, args: list[str] | None = None, env: dict | None = None,
               timeout: float = 600) -> subprocess.CompletedProcess:
    """Run Python code in a fresh interpreter (same venv), returning the completed process."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run([sys.executable, "-c", code, *(args or [])], capture_output=True,
                          text=True, env=full_env, timeout=timeout, cwd=ROOT)


def tree_snapshot(root: Path) -> dict[str, bytes]:
    """``{relative path: bytes}`` of every file (and '' for every dir) under root."""
    snap: dict[str, bytes] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        snap[rel] = p.read_bytes() if p.is_file() else b"<dir>"
    return snap


def artifact_folder(zoo: Path, policy_id: str) -> Path:
    """The content-addressed folder a zoo's manifest lists for ``policy_id``."""
    import jumpstart_zoo as jz

    return Path(zoo) / jz.Registry(zoo).resolve(policy_id)["artifact_path"]


def reweighted_run(run_dir: Path, dest: Path, scale: float) -> Path:
    """A copy of a run directory whose weights are all multiplied by ``scale`` (new model bytes)."""
    import json

    from safetensors.torch import load_file

    from jumpstart_zoo.artifacts.files import write_run

    tensors = {k: v * scale if v.is_floating_point() else v
               for k, v in load_file(str(Path(run_dir) / "model.safetensors")).items()}
    config = json.loads((Path(run_dir) / "config.json").read_text())
    provenance = json.loads((Path(run_dir) / "provenance.json").read_text())
    return write_run(dest, tensors, config, provenance)


@contextlib.contextmanager
def stored_spec_edited(minari_dir: Path, minari_id: str, edit, key: str = "env_spec"):
    """Rewrite a local dataset's stored env spec with ``edit(spec_doc)``; restore afterwards.

    ``key`` is ``env_spec`` or ``eval_env_spec`` of the Minari metadata.
    """
    path = minari_dir / minari_id / "data" / "metadata.json"
    original = path.read_text()
    meta = json.loads(original)
    doc = json.loads(meta[key])
    edit(doc)
    meta[key] = json.dumps(doc)
    path.write_text(json.dumps(meta))
    try:
        yield
    finally:
        path.write_text(original)


def record_d4rl_pointmaze(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, steps: int) -> None:
    """A tiny dataset recorded like Minari's D4RL PointMaze data: a continuing task with a huge
    limit, its eval env at 300 steps, under ``D4RL/pointmaze/umaze-v2`` in ``tmp_path/minari``."""
    import gymnasium as gym
    import gymnasium_robotics
    from minari import DataCollector

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    gym.register_envs(gymnasium_robotics)
    env = DataCollector(gym.make("PointMaze_UMaze-v3", continuing_task=True, max_episode_steps=1_000_000))
    env.reset(seed=0)
    for _ in range(steps):
        env.step(env.action_space.sample())
    env.create_dataset(dataset_id="D4RL/pointmaze/umaze-v2", algorithm_name="random (test fixture)",
                       eval_env=gym.make("PointMaze_UMaze-v3", max_episode_steps=300).spec)
