"""The README's main job: the study's pipeline, end to end, on datasets the project generates.

1. Generate the offline demo suite with Minari's ``DataCollector`` (seeded, deterministic).
2. Run short sweeps (random search over the study's search spaces, Optuna study in
   ``$JUMPSTART_ZOO_HOME/sweeps.db``): BC, BCP, BCQ, CQL, DT, IQL, ReBRAC and the native
   chunked ACT, VQ-BeT and Diffusion Policy on the scripted pendulum data; BC, BCP, BCQ, CQL,
   IQL, ReBRAC on PointMaze; BC, CQL, IQL, ReBRAC on the medium pendulum and dense PointMaze
   data (:data:`CONTINUOUS_ALGORITHMS`); the discrete BC, CQL, DT on the Atari one (Freeway
   frames, 84×84 grayscale, 4 stacked). Every trial is evaluated by the harness
   (protocol ``demo``: 10 episodes; ``demo-atari``: 3 episodes of at most 600 steps, the
   length of the Freeway data's episodes) and published as ``<algo>/<dataset>/trial-<n>``.
3. Retrain the 95th-percentile BC configuration on the InvertedPendulum expert data over 5 seeds
   (``seed-0``…``seed-4``, alias ``p95``; alias ``best`` on the top trial).
4. Print the leaderboard (IQM and optimality gap of the top-25% dataset scores, 95% CIs), check
   the pipeline's correctness bar (best BC trial clearly above 0.5 on the scripted
   InvertedPendulum, PointMaze and Freeway data; the demo fails otherwise), and load one
   policy by id.

``make demo`` then evaluates ``bc/demo-invertedpendulum-expert/p95`` with the harness, writing
an MCAP log, and audits it (``jumpstart-eval audit --replay``); this package never imports the
harness. The budgets are tiny (hundreds to a few thousand gradient steps, not the study's 500k),
so the scores of the slower learners mean little: the demo shows the pipeline, not the ranking.
Scores are the study's normalization, ``R_expert`` = the dataset's mean return, except on the
noisy ``medium`` pendulum data (mean return about 51), which is scored against its expert
sibling's mean (``manifests/expert_references.json``; the references name it), as the study
gives PointMaze expert returns of its own: a policy that balances the pendulum for 1000 steps
scores about 1 there, not 20.

Rerunning is cheap: datasets are regenerated identically, finished sweeps are resumed (nothing
left to run), the p95 seeds are retrained.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from .errors import JumpStartZooError
from .paths import default_zoo, zoo_home

__all__ = ["DemoSweep", "DEMO_SWEEPS", "CorrectnessBarFailed", "demo_sweeps", "start_order", "run_demo",
           "BAR_DATASETS", "DISCRETE_BAR", "EXPECTED_TRIAL_S", "P95"]


class CorrectnessBarFailed(JumpStartZooError, RuntimeError):
    """The best BC trial on a scripted demo dataset did not clear a normalized score of 0.5."""


@dataclass(frozen=True)
class DemoSweep:
    """One sweep of the demo: ``trials`` random-search trials of ``steps`` gradient steps."""

    algorithm: str
    dataset: str
    trials: int
    steps: int
    batch_size: int
    protocol: str
    model: str | None = None
    initial: dict | None = None

    @property
    def fixed(self) -> dict:
        """The sweep's fixed settings.

        Batch size; the model size preset of chunked policies; a constant LR for the d3rlpy
        algorithms the study warms up (:data:`CONSTANT_LR`).
        """
        return {"batch_size": self.batch_size, **({"model": self.model} if self.model else {}),
                **({"schedule": "constant"} if self.algorithm in CONSTANT_LR else {})}


#: d3rlpy algorithms whose study schedule (1000-step warmup, then cosine to 0) the demo's budgets
#: of 20-3000 steps cannot carry: measured, BC's first pendulum trial (3000 steps) scored 0.605
#: with the study's warmup + cosine and 1.000 with a constant rate (seeds 0 and 2 alike). The
#: demo trains them at a constant rate and records it (``schedule`` in the manifest's
#: hyperparameters); ``train``/``sweep`` keep the study's schedule by default.
CONSTANT_LR = frozenset({"bc", "bcp", "dt"})


CONTINUOUS = ("demo-invertedpendulum-expert", "demo-pointmaze-umaze",
              "demo-invertedpendulum-medium", "demo-pointmaze-umaze-dense")
#: The discrete demo data: Freeway, where the scripted player scores 8.6 in 600 steps, holding UP
#: 7 (normalized 0.81) and random play 0 (on Breakout every policy that never learned to serve
#: scored the same -0.198).
ATARI = "demo-atari-freeway"
#: The continuous datasets of the correctness bar (near-deterministic scripted experts).
BAR_DATASETS = ("demo-invertedpendulum-expert", "demo-pointmaze-umaze")
#: The discrete one: BC trained on the Freeway player's frames (a policy that has learned to
#: hold UP clears it; one that has not scores about 0).
DISCRETE_BAR = (ATARI,)
#: algorithm → (gradient steps, batch size) on the continuous / Atari demo data.
#: BC/BCP on the pendulum need ~3000 steps at the sampled learning rates (1000 left the first
#: trial at 0.31); on PointMaze 1500 suffice. DT is the slowest per step and per evaluation
#: step (a transformer over its context).
CONTINUOUS_BUDGET = {"bc": (3000, 256), "bcp": (3000, 256), "bcq": (300, 128), "cql": (200, 64),
                     "dt": (60, 16), "iql": (500, 256), "rebrac": (300, 256)}
POINTMAZE_STEPS = {"bc": 1500, "bcp": 1500}
#: The d3rlpy algorithms each continuous dataset is swept with (the demo's time budget: every
#: algorithm runs on the pendulum expert data; BC and the three offline-RL learners on the noisy
#: medium and the dense-reward data, where they are expected to differ; DT, whose 60 steps learn
#: nothing here, on the pendulum only).
CONTINUOUS_ALGORITHMS = {
    "demo-invertedpendulum-expert": ("bc", "bcp", "bcq", "cql", "dt", "iql", "rebrac"),
    "demo-pointmaze-umaze": ("bc", "bcp", "bcq", "cql", "iql", "rebrac"),
    "demo-invertedpendulum-medium": ("bc", "cql", "iql", "rebrac"),
    "demo-pointmaze-umaze-dense": ("bc", "cql", "iql", "rebrac"),
}
#: ACT, VQ-BeT and Diffusion Policy (native chunked policies, "small" model sizes) on the
#: scripted pendulum data (``tests/test_chunked.py`` checks their bar on PointMaze too).
CHUNKED_BUDGET = {"act": (1500, 64), "vqbet": (1500, 64), "diffusion": (1500, 64)}
CHUNKED_DATASETS = ("demo-invertedpendulum-expert",)
#: Their sweeps start from these configurations (inside the study's space; one trial each, so a
#: random draw such as ACT's first, learning rate 4e-4, would leave them under-trained here).
CHUNKED_INITIAL = {
    "act": {"learning_rate": 1e-3, "kl_weight": 10.0, "chunk_size": 8, "action_horizon": 4},
    "vqbet": {"learning_rate": 1e-3, "offset_learning_rate": 1e-3, "chunk_size": 8, "action_horizon": 1},
    # Horizon 1: the pendulum expert's later chunk actions are mostly its noise (a_{t+1} given
    # s_t has std 0.090 against 0.094 unconditioned); a sampler that executes 4 of them plays
    # that noise open-loop (0.48 against 0.78 at horizon 1, 1500 steps).
    "diffusion": {"learning_rate": 1e-3, "diffusion_steps": 50, "inference_steps": 20, "chunk_size": 8,
                  "action_horizon": 1},
}
#: On Freeway (the study: batch 256, ~15k steps for BC, 250k for CQL): BC 200 steps of batch 64
#: (about 25 s of training on one core); CQL and DT (3-10x BC's cost a step) token budgets; the
#: discrete BCP and BCQ are covered by the test suite, not the demo. Measured: BC 0.81 at 100, 200
#: and 500 steps alike (return 7 = holding UP; 1500 steps learn no more of the player's waiting),
#: CQL 0.81, DT 0.81. A Freeway trial's other cost is the random reference (100 episodes of 600
#: steps, every seeded reset reloading the ROM: ~70 s), computed once for the three.
ATARI_BUDGET = {"bc": (200, 64), "cql": (100, 32), "dt": (20, 8)}
P95 = ("bc", "demo-invertedpendulum-expert")


def demo_sweeps(quick: bool = False) -> list[DemoSweep]:
    """The demo's sweeps: one trial each, but 2 of BC on the pendulum expert data (:data:`P95`).

    The p95 retrain ranks that pair's trials; every other sweep shows the pipeline with one
    random-search trial (measured: the first BC trial clears the bar on PointMaze and Freeway,
    1.014 and 0.814).

    ``quick`` (the test suite's smoke run) keeps BC's sweeps on the bar datasets (Freeway's
    included) as they are and cuts every other sweep to one trial of 5 gradient steps (and the
    p95 retrains to 5 steps).
    """
    out = []
    for ds in CONTINUOUS:
        for algo in CONTINUOUS_ALGORITHMS[ds]:
            steps, batch = CONTINUOUS_BUDGET[algo]
            trials = 2 if (algo, ds) == P95 else 1
            if "pointmaze" in ds:
                steps = POINTMAZE_STEPS.get(algo, steps)
            if quick and not (algo == "bc" and ds in BAR_DATASETS):
                trials, steps = 1, 5
            out.append(DemoSweep(algo, ds, trials, steps, batch, "demo"))
    for ds in CHUNKED_DATASETS:
        for algo, (steps, batch) in CHUNKED_BUDGET.items():
            out.append(DemoSweep(algo, ds, 1, 5 if quick else steps, batch, "demo", "small",
                                 CHUNKED_INITIAL[algo]))
    for algo, (steps, batch) in ATARI_BUDGET.items():
        trials = 1
        if quick and algo != "bc":
            trials, steps = 1, 5
        out.append(DemoSweep(algo, ATARI, trials, steps, batch, "demo-atari"))
    return out


DEMO_SWEEPS = demo_sweeps()
#: (algorithm, dataset) → the full demo's gradient steps (the budget a quick sweep's cost scales by).
_FULL_STEPS = {(d.algorithm, d.dataset): d.steps for d in DEMO_SWEEPS}


def _rollout(policy, env_id: str, seed: int) -> tuple[float, int]:
    """One episode in the real env with batch-of-one ``act`` calls."""
    import gymnasium as gym

    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    total, steps, reward, done = 0.0, 0, 0.0, False
    while not done:
        action = policy.act(obs[None], rewards=np.array([reward]))[0]
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        steps += 1
        done = terminated or truncated
    env.close()
    return total, steps


def _leaderboard_table(console: Console) -> None:
    from .analysis.leaderboard import leaderboard
    from .analysis.scores import zoo_scores

    board = leaderboard(zoo_scores(default_zoo()), np.random.default_rng(0), by="action_space",
                        reps=1000)
    table = Table(title="leaderboard (top-25% trial mean per dataset; IQM and optimality gap, 95% CI)")
    for col in ("actions", "algo", "n", "IQM [95% CI]", "optimality gap [95% CI]"):
        table.add_column(col, no_wrap=True)
    for r in board.itertuples(index=False):
        table.add_row(r.group, r.algorithm, str(r.n_datasets),
                      f"{r.iqm:.2f} [{r.iqm_low:.2f}, {r.iqm_high:.2f}]",
                      f"{r.optimality_gap:.2f} [{r.og_low:.2f}, {r.og_high:.2f}]")
    console.print(table)


def _check_bar(console: Console) -> None:
    from . import api

    for ds in BAR_DATASETS + DISCRETE_BAR:
        df = api.list_policies(algorithm="bc", dataset=ds, sort="score", top=None,
                               columns=["policy_id", "trial", "normalized_score"])
        df = df[df["trial"].notna()]
        best = df.iloc[0]
        ok = best["normalized_score"] > 0.5
        console.print(f"correctness bar, {ds}: best BC trial {best['policy_id']} scores "
                      f"{best['normalized_score']:.3f} ({'passes' if ok else 'FAILS'}: > 0.5)")
        if not ok:
            raise CorrectnessBarFailed(
                f"best BC trial on {ds} scores {best['normalized_score']:.3f} <= 0.5: something "
                "between data, training, preprocessing and evaluation is wrong")


def _init_worker() -> None:
    import torch

    from .env_packages import quiet_banners

    quiet_banners()  # a spawned worker imports d3rlpy (and gym's banner) afresh
    torch.set_num_threads(1)


def _pool(workers: int) -> ProcessPoolExecutor:
    """Worker processes for the sweeps (spawned: each imports torch afresh, one thread each)."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                               initializer=_init_worker)


def generation_order(sweeps: list[DemoSweep]) -> list[str]:
    """The datasets the sweeps need, in the order they are generated.

    The p95 pair's first (its seeds follow its sweep), then by the expected seconds of their
    sweeps, most first (:func:`start_order`'s costs).
    """
    cost: dict[str, float] = {}
    for s in sweeps:
        cost[s.dataset] = cost.get(s.dataset, 0.0) + _cost(s)
    return sorted(cost, key=lambda d: (d != P95[1], -cost[d]))


def _generate(name: str) -> tuple[str, str, float, float]:
    """One demo dataset, generated in a worker: ``(name, content sha256, seconds, CPU seconds)``."""
    import warnings

    from .datasets import demo as demo_data
    from .datasets.minari_io import content_sha256

    t0, c0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():  # another worker's dataset, half written, is listed by Minari
        warnings.filterwarnings("ignore", message="Misconfigured dataset")
        digest = content_sha256(demo_data.generate(name, seed=0))
    return name, digest, time.perf_counter() - t0, time.process_time() - c0


def _run_sweep(s: DemoSweep) -> tuple[float | None, int, float, float]:
    """One demo sweep in a worker: ``(best score, failed trials, seconds, CPU seconds)``."""
    from .train.sweep import sweep

    t0, c0 = time.perf_counter(), time.process_time()
    report = sweep(s.algorithm, s.dataset, trials=s.trials, search="random", steps=s.steps,
                   d3rlpy_kwargs=s.fixed, protocol=s.protocol,
                   initial=[s.initial] if s.initial else None, progress=False)
    return ((report.best[1] if report.best else None), len(report.failed),
            time.perf_counter() - t0, time.process_time() - c0)


def _run_seed(seed: int, steps: int) -> tuple[str, float, float]:
    """One p95 seed in a worker (the p95 trial read from the zoo): ``(id, seconds, CPU seconds)``."""
    from .train.baselines import p95_config, retrain_seed

    t0, c0 = time.perf_counter(), time.process_time()
    study, fixed = p95_config(None, *P95)
    pid = retrain_seed(*P95, seed, study=study, fixed=fixed, steps=steps, protocol="demo")
    return pid, time.perf_counter() - t0, time.process_time() - c0


#: CPU seconds one trial of a sweep took (a full ``jumpstart-zoo demo``, 2026-12-21, both workers
#: busy), by algorithm and protocol: the order the sweeps start in, longest first, so that the
#: last to finish is a short one (longest-processing-time-first scheduling). Unlisted pairs
#: count 30 s.
EXPECTED_TRIAL_S = {("diffusion", "demo"): 165.0, ("act", "demo"): 92.0, ("dt", "demo"): 73.0,
                    ("cql", "demo"): 55.0, ("bcp", "demo"): 50.0, ("bc", "demo"): 45.0,
                    ("vqbet", "demo"): 33.0, ("bcq", "demo"): 30.0, ("iql", "demo"): 30.0,
                    ("rebrac", "demo"): 12.0, ("bc", "demo-atari"): 60.0,
                    ("dt", "demo-atari"): 80.0, ("bcp", "demo-atari"): 76.0,
                    ("cql", "demo-atari"): 62.0, ("bcq", "demo-atari"): 58.0}


def _cost(s: DemoSweep) -> float:
    """Expected seconds of a sweep: :data:`EXPECTED_TRIAL_S` × trials × its share of the budget."""
    per = EXPECTED_TRIAL_S.get((s.algorithm, s.protocol), 30.0)
    return per * s.trials * s.steps / max(1, _FULL_STEPS.get((s.algorithm, s.dataset), s.steps))


def start_order(sweeps: list[DemoSweep]) -> list[DemoSweep]:
    """The sweeps in the order they start: the p95 pair first, then the longest first.

    The p95 pair's seeds follow it into the pool; the rest are sorted by expected seconds
    (:data:`EXPECTED_TRIAL_S` × trials × steps relative to the demo's budget). A sweep is
    queued when its dataset exists (:func:`generation_order`), in this order.
    """
    return sorted(sweeps, key=lambda s: ((s.algorithm, s.dataset) != P95, -_cost(s)))


def run_demo(out: Path | None = None, *, quick: bool = False, workers: int | None = None) -> None:
    """Run the demo end to end (see module docstring); prints progress, a summary, phase times.

    The datasets are generated, and sweeps of different (algorithm, dataset) pairs run, side by
    side in ``workers`` processes (default: the CPU count), each with one torch thread, longest
    first (:func:`generation_order`, :func:`start_order`);
    the p95 seeds join the same pool as soon as their sweep has finished. Trials publish into
    the one zoo (atomic, locked) and their Optuna studies share one SQLite file.

    Raises:
        CorrectnessBarFailed: the pipeline's correctness bar was missed.
    """
    from . import api, catalog
    from .train.baselines import set_baseline_aliases

    if out is not None:
        os.environ["JUMPSTART_ZOO_HOME"] = str(Path(out).resolve())
    console = Console()
    t0 = time.perf_counter()
    phases: list[tuple[str, float]] = []
    console.rule(f"JumpStart Zoo demo — home {zoo_home()}")
    sweeps = start_order(demo_sweeps(quick))
    workers = max(1, workers or os.cpu_count() or 1)
    p95_steps = 5 if quick else next(s.steps for s in sweeps if (s.algorithm, s.dataset) == P95)
    hashes: dict[str, str] = {}
    seeds: dict[int, str] = {}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console) as prog:
        t = time.perf_counter()
        needed = generation_order(sweeps)
        gen_task = prog.add_task(f"generating {len(needed)} demo datasets", total=len(needed))
        n_trials = sum(s.trials for s in sweeps)
        task = prog.add_task(f"sweeps ({workers} worker processes)", total=n_trials)
        seed_task = prog.add_task(f"retrain p95 {P95[0]}/{P95[1]} over 5 seeds", total=5)
        from .train.sweep import default_storage, open_storage

        open_storage(default_storage())  # create the schema once, before the workers race on it
        pool = _pool(workers)
        try:
            # The datasets are generated in the pool (the p95 pair's first). A sweep is ready once
            # its dataset exists; the pool holds at most `workers` jobs, and a free worker takes the
            # first ready job in start order (the p95 pair, then the longest; the p95 seeds are
            # ready when that sweep is done), so a long sweep never waits behind short ones.
            waiting, ready, pending = list(needed), [], {}
            seed_cost = EXPECTED_TRIAL_S[("bc", "demo")]

            def fill() -> None:
                while len(pending) < workers and (waiting or ready):
                    if waiting:
                        name = waiting.pop(0)
                        pending[pool.submit(_generate, name)] = ("dataset", name)
                        continue
                    ready.sort(key=lambda entry: entry[0])
                    job = ready.pop(0)[1]
                    fut = (pool.submit(_run_seed, job, p95_steps) if isinstance(job, int)
                           else pool.submit(_run_sweep, job))
                    pending[fut] = job

            fill()
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    job = pending.pop(fut)
                    if isinstance(job, tuple):
                        name, digest, seconds, cpu = fut.result()
                        hashes[name] = digest
                        prog.console.print(f"  dataset {name} ({seconds:.0f} s, {cpu:.0f} s of CPU)")
                        prog.advance(gen_task)
                        ready.extend((((s.algorithm, s.dataset) != P95, -_cost(s)), s)
                                     for s in sweeps if s.dataset == name)
                        continue
                    if isinstance(job, int):
                        pid, seconds, cpu = fut.result()
                        seeds[job] = pid
                        prog.console.print(f"  {pid}: p95 configuration, seed {job} ({seconds:.0f} s, "
                                           f"{cpu:.0f} s of CPU)")
                        prog.advance(seed_task)
                        continue
                    best, n_failed, seconds, cpu = fut.result()
                    text = f"best {best:.3f}" if best is not None else "no completed trial"
                    failed = f", {n_failed} failed" if n_failed else ""
                    prog.console.print(f"  {job.algorithm}/{job.dataset}: {job.trials} trial(s) of "
                                       f"{job.steps} steps, {text}{failed} ({seconds:.0f} s, "
                                       f"{cpu:.0f} s of CPU)")
                    prog.advance(task, job.trials)
                    if (job.algorithm, job.dataset) == P95:  # its trials are in: the seeds can start
                        ready.extend(((True, -seed_cost), k) for k in range(5))
                fill()
                prog.console.file.flush()
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)  # stop queued work; running jobs end
            raise
        pool.shutdown(wait=True)
        set_baseline_aliases(None, *P95, seeds[0])
        phases.append((f"{len(needed)} datasets, {len(sweeps)} sweeps ({n_trials} trials) and 5 p95 "
                       f"seeds, {workers} workers", time.perf_counter() - t))
    for name, digest in hashes.items():
        console.print(f"dataset {name}: content sha256 {digest[:16]}…")
    n = len(api.list_policies(top=None, sort=None))
    console.print(f"zoo {default_zoo()}: {n} policies; p95 seeds "
                  f"{', '.join(seeds[k] for k in sorted(seeds))}")
    t = time.perf_counter()
    _leaderboard_table(console)
    _check_bar(console)
    phases.append(("leaderboard (1000 bootstrap draws) and correctness bar", time.perf_counter() - t))

    # --quick retrains p95 for 5 steps only: roll out the best trial there instead
    t = time.perf_counter()
    pid = f"{P95[0]}/{P95[1]}/{'best' if quick else 'p95'}"
    policy = api.load(pid)
    entry = catalog.get(P95[1])
    ret, steps = _rollout(policy, entry.env_id, seed=12345)
    console.print(f"loaded {pid} → {policy!r}; one {entry.env_id} episode: return {ret:.1f} "
                  f"in {steps} steps")
    phases.append((f"load {pid} by id, one episode", time.perf_counter() - t))
    _phase_table(console, phases, time.perf_counter() - t0)


def _phase_table(console: Console, phases: list[tuple[str, float]], total: float) -> None:
    table = Table(title="demo: time of each phase")
    table.add_column("phase")
    table.add_column("seconds", justify="right")
    for name, seconds in phases:
        table.add_row(name, f"{seconds:.1f}")
    table.add_row("in all", f"{total:.1f}")
    console.print(table)
    console.print(f"demo finished in {total:.1f} s")
