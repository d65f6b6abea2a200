"""Shared fixtures: isolated homes, tiny real Minari datasets, tiny trained runs.

Every test gets its own ``JUMPSTART_ZOO_HOME`` and Hugging Face cache under ``tmp_path``
(autouse). The tiny datasets are generated once per session with Minari's ``DataCollector``
on the real envs and kept in a session folder pointed to by ``MINARI_DATASETS_PATH``.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

# a real PostgreSQL server (postgres_server, postgres_url); how `make test` spreads over the cores
pytest_plugins = ["pg_server", "xdist_plan"]

ROOT = Path(__file__).resolve().parents[1]

if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs one xdist worker per core: each worker, and every process it starts,
    # computes on one thread (two OpenMP pools of two threads on two cores spin against each
    # other: the chunked bar tests ran 3-5x slower). Set before anything imports torch.
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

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
               timeout: float = 600, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run Python code in a fresh interpreter (same venv), returning the completed process.

    It runs in ``cwd`` (default: the repository root).
    """
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run([sys.executable, "-c", code, *(args or [])], capture_output=True,
                          text=True, env=full_env, timeout=timeout, cwd=cwd or ROOT)


def tree_snapshot(root: Path) -> dict[str, bytes]:
    """``{relative path: bytes}`` of every file (and '' for every dir) under root."""
    snap: dict[str, bytes] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        snap[rel] = p.read_bytes() if p.is_file() else b"<dir>"
    return snap


#: Hostile inputs refused with their trees checked unchanged (:func:`leaves_unchanged`), per
#: test file; printed at the end of the run ("hostile inputs tried / refused cleanly").
CLEAN_REFUSALS: collections.Counter[str] = collections.Counter()
#: Files above this size are compared by size, inode and mtime, not read (a sparse 3 GiB file).
_HASHED_FILE_BYTES = 64 * 1024**2


def tree_state(root: Path) -> dict[str, tuple]:
    """``{relative path: state}`` of everything under ``root``, never following a symlink.

    A regular file's state is its mode and sha256 (over 64 MiB: mode, size, inode and mtime);
    a symlink's its target; a folder's its mode; a FIFO or device its type (never opened).
    A missing ``root`` is ``{}``.
    """
    import hashlib
    import stat

    out: dict[str, tuple] = {}
    if not os.path.lexists(root):
        return out
    for folder, dirs, files in os.walk(root):  # does not descend into symlinked folders
        for name in sorted(dirs + files):
            path = os.path.join(folder, name)
            st = os.lstat(path)
            rel, mode = os.path.relpath(path, root), stat.S_IMODE(st.st_mode)
            if stat.S_ISLNK(st.st_mode):
                out[rel] = ("link", os.readlink(path))
            elif stat.S_ISDIR(st.st_mode):
                out[rel] = ("dir", mode)
            elif stat.S_ISREG(st.st_mode) and st.st_size > _HASHED_FILE_BYTES:
                out[rel] = ("big file", mode, st.st_size, st.st_ino, st.st_mtime_ns)
            elif stat.S_ISREG(st.st_mode):
                with open(path, "rb") as f:
                    out[rel] = ("file", mode, hashlib.file_digest(f, "sha256").hexdigest())
            else:
                out[rel] = ("other", stat.S_IFMT(st.st_mode), mode)
    return out


@contextlib.contextmanager
def leaves_unchanged(*roots: Path):
    """Assert the block leaves ``roots``, ``$JUMPSTART_ZOO_HOME`` and the working directory as
    they were (:func:`tree_state`), and count it in :data:`CLEAN_REFUSALS`.

    The block runs in a fresh, empty working directory (``<home>/../hostile_cwd``), so that
    "the working directory is unchanged" is checked byte for byte; the previous one is restored
    after. Wrap one crafted input's refusal (its ``pytest.raises``) in it. Yields that working
    directory (a subprocess started inside should be given it as its ``cwd``).
    """
    home = Path(os.environ["JUMPSTART_ZOO_HOME"])
    home.mkdir(parents=True, exist_ok=True)
    cwd = home.parent / "hostile_cwd"
    cwd.mkdir(exist_ok=True)
    trees = [*(Path(r) for r in roots), home, cwd]
    before = [tree_state(t) for t in trees]
    old = os.getcwd()
    os.chdir(cwd)
    try:
        yield cwd
    finally:
        os.chdir(old)
    for tree, was in zip(trees, before, strict=True):
        now = tree_state(tree)
        changed = sorted(k for k in set(was) | set(now) if was.get(k) != now.get(k))
        assert now == was, f"{tree} changed: {changed[:10]}"
    test = os.environ.get("PYTEST_CURRENT_TEST", "?").split("::")[0]
    CLEAN_REFUSALS[os.path.basename(test)] += 1


#: What this process has already reported of :data:`CLEAN_REFUSALS`, and the totals of every
#: report received (under pytest-xdist the counting happens in the workers; their test reports
#: carry the counts to the controller, which prints them).
_SENT: collections.Counter[str] = collections.Counter()
_RECEIVED: collections.Counter[str] = collections.Counter()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Any:
    """Attach the refusals a test counted to its teardown report (``user_properties``)."""
    outcome = yield
    if call.when == "teardown":
        delta = CLEAN_REFUSALS - _SENT
        if delta:
            outcome.get_result().user_properties.append(("clean_refusals", dict(delta)))
            _SENT.update(delta)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    for key, value in report.user_properties:
        if key == "clean_refusals":
            _RECEIVED.update(value)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """Print the clean refusals counted (the count BENCHMARKS.md's hostile-input table quotes)."""
    if getattr(terminalreporter.config, "workerinput", None) is not None:
        return  # an xdist worker: the controller prints the totals
    if _RECEIVED:
        terminalreporter.section("hostile inputs refused, zoo/home/cwd checked unchanged")
        for name, n in sorted(_RECEIVED.items()):
            terminalreporter.write_line(f"{name}: {n}")
        terminalreporter.write_line(f"total: {sum(_RECEIVED.values())}")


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


def stop_process(proc: subprocess.Popen, timeout: float = 20) -> None:
    """Terminate a server the test started; kill it if it has not exited within ``timeout`` s."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def site_world(base: Path) -> dict[str, Any]:
    """A zoo with one published bc trial (a claimed evaluation) and a run to submit, under ``base``.

    Returns ``{"base", "zoo", "run" (the run folder to submit, trial 7), "trained" (the
    ``TrainedRun``)}``: what the site tests submit against.
    """
    import jumpstart_zoo as jz
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    run = train("bc", CONTINUOUS, n_steps=2, seed=0, d3rlpy_kwargs=dict(TINY))
    published = export_run(run, base / "published", trial=0, search="random",
                           evaluation={"normalized_score": 0.5, "return_mean": 5.0, "return_std": 1.0,
                                       "protocol_id": "p-test", "returns": [5.0]})
    jz.publish([published], zoo=base / "zoo", verify=False)
    submitted = export_run(run, base / "submitted", trial=7, search="random")
    return {"base": base, "zoo": base / "zoo", "run": submitted, "trained": run}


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
