"""Training loop of the chunked policies (native torch, CPU or CUDA), returning a ``TrainedRun``.

Same contract as the d3rlpy path (:func:`jumpstart_zoo.train.d3rlpy_run.train`): study
hyperparameters validated first (names, types, ranges), so bad input fails before any training;
every random draw seeded; the result exports through the ``chunked`` backend.

- **Chunking** is clamped as the study did, never rejected
  (:func:`~jumpstart_zoo.train.hyperparameters.clamp_chunking`): ``action_horizon`` ≤
  ``chunk_size``, ``inference_steps`` ≤ ``diffusion_steps``. The values used go into the
  artifact's backend config and the recorded hyperparameters; the clamp itself
  (``{"action_horizon": {"requested": 12, "used": 8}}``) into the run's ``extra["clamped"]``.
- **Optimizers**: AdamW (betas, eps from ``manifests/study/<algorithm>.json``; decoupled
  ``weight_decay`` on every parameter) with gradient-norm clipping at ``grad_clip`` per
  optimizer, as d3rlpy's ``OptimizerWrapper``. One optimizer over every parameter, or the
  model's own plan (VQ-BeT: ``vqvae``, ``bin``, ``offset`` over three stages).
- **LR schedule** per optimizer (``fixed["schedule"]``; default the study file's kind):
  ``warmup-cosine``, ``study-chained`` (the study's torch objects) or ``constant``
  (:func:`~jumpstart_zoo.train.schedules.make_scheduler`), over that optimizer's own steps with
  its warmup from the study file (VQ-BeT's ``schedule.optimizers``); a schedule advances only
  when its optimizer steps. Recorded in the hyperparameters (``schedule``) and in
  ``extra["schedule"]`` (per optimizer: steps, warmup, base rate).
- **Metrics** (``fit_metrics``, every ``max(1, N // 20)`` steps): the loss and its parts, the
  stage, each stepped optimizer's rate before the step (``lr_<optimizer>``), VQ-BeT's code
  usage, and ``elapsed_s`` (seconds since the loop started, after the step).
- A non-finite loss stops the run early; the pipeline then refuses to publish it.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any

import numpy as np

from .. import catalog, study_config
from ..datasets.minari_io import content_sha256
from ..devices import resolve_device
from ..errors import InvalidOption, UnknownAlgorithm
from .backend import ChunkedTrained
from .base_models import MODELS, build_model, default_hyperparameters, normalization_modes, resolve_model
from .data import load_chunk_data
from .diffusion import EMA

__all__ = ["train_chunked", "CHUNKED_FIXED", "optimizer_plan"]

#: Fixed (non-searched) settings a run may give: batch size, model preset/sizes, LR schedule.
CHUNKED_FIXED = ("batch_size", "model", "schedule")


def optimizer_plan(algorithm: str, net: Any, params: dict[str, Any], n_steps: int,
                   kind: str) -> tuple[dict[str, dict[str, Any]], list[tuple[str, int, list[str]]]]:
    """Optimizers (with their schedules' steps and warmups) and stages of a run.

    Returns:
        ``(optimizers, stages)``: ``{name: {"params", "lr", "steps", "warmup_steps"}}`` and
        ``[(stage, steps, [optimizer names])]``. A model without ``training_plan`` gets one
        optimizer ``main`` over every parameter for ``n_steps``. Warmups come from the study
        file (per optimizer where it lists them), clamped to the optimizer's steps − 1; 0 for
        ``constant``.

    Raises:
        InvalidOption: an unknown schedule kind.
    """
    from ..train.schedules import check_schedule

    plan = (net.training_plan(params, n_steps) if hasattr(net, "training_plan") else
            {"optimizers": {"main": {"params": list(net.parameters()),
                                     "lr": float(params["learning_rate"]), "steps": n_steps}},
             "stages": [("train", n_steps, ["main"])]})
    sched = study_config.load(algorithm).get("schedule", {})
    per = sched.get("optimizers", {})
    opts = {}
    for name, o in plan["optimizers"].items():
        cfg = per.get(name, {})
        warm = int(cfg.get("warmup_steps", sched.get("warmup_steps", 0)))
        if "max_warmup_fraction" in cfg:  # VQ-VAE: min(1000, V // 2)
            warm = min(warm, int(o["steps"] * float(cfg["max_warmup_fraction"])))
        if kind == "constant":
            warm = 0
        elif o["steps"] > 0:  # at most steps - 1, as the schedule itself clamps it
            warm = check_schedule(kind, int(o["steps"]), warm)[1]
        opts[name] = {**o, "warmup_steps": warm}
    return opts, [(s, int(k), list(names)) for s, k, names in plan["stages"]]


def train_chunked(algorithm: str, dataset: str, *, n_steps: int, seed: int = 0,
                  hyperparameters: dict[str, Any] | None = None,
                  fixed: dict[str, Any] | None = None, show_progress: bool = False,
                  device: str | None = "cpu") -> Any:
    """Train a chunked algorithm on a continuous-action, state-observation dataset.

    Args:
        algorithm: ``act``, ``vqbet`` or ``diffusion``.
        dataset: catalog dataset (continuous actions, vector observations).
        n_steps: gradient steps.
        seed: seeds torch and the batch sampler.
        show_progress: a tqdm bar over gradient steps.
        hyperparameters: study hyperparameters (defaults from the model table fill the rest).
        fixed: ``batch_size`` (default the study file's, 256), ``model`` (``"study"`` (default),
            ``"lerobot"`` (alias ``"default"``), ``"small"``, or a dict of sizes) and
            ``schedule`` (``"warmup-cosine"`` (default), ``"study-chained"``, ``"constant"``).
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``auto``
            (:func:`~jumpstart_zoo.devices.resolve_device`); batches are sampled on the CPU and
            moved there. The exported tensors are CPU tensors; the device is recorded in
            provenance.

    Returns:
        A :class:`~jumpstart_zoo.train.d3rlpy_run.TrainedRun` whose ``algo`` is a
        :class:`~jumpstart_zoo.chunked.backend.ChunkedTrained`.

    Raises:
        UnknownAlgorithm: not a chunked algorithm, or a dataset it cannot handle.
        HyperparameterError: a bad hyperparameter.
        InvalidOption: an unknown fixed setting, model preset or size, or schedule.
        DeviceError: a device this machine does not have.
        ValueError: ``n_steps`` < 1.
    """
    import torch

    from ..train.d3rlpy_run import TrainedRun
    from ..train.hyperparameters import clamp_chunking, validate
    from ..train.schedules import SCHEDULE_KINDS, make_scheduler

    if algorithm not in MODELS:
        raise UnknownAlgorithm(algorithm, sorted(MODELS), reason="not a chunked algorithm")
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    where = resolve_device(device)
    fixed = dict(fixed or {})
    unknown = sorted(set(fixed) - set(CHUNKED_FIXED))
    if unknown:
        raise InvalidOption(f"fixed setting of {algorithm}", unknown[0], list(CHUNKED_FIXED))
    doc = study_config.load(algorithm)
    kind = fixed.get("schedule", doc.get("schedule", {}).get("kind", "constant"))
    if kind not in SCHEDULE_KINDS:
        raise InvalidOption("schedule", kind, list(SCHEDULE_KINDS))
    entry = catalog.get(dataset)
    requested = {**default_hyperparameters(algorithm),
                 **validate(algorithm, entry.action_space, hyperparameters or {})}
    params, clamped = clamp_chunking(requested)
    choice = resolve_model(algorithm, fixed.get("model"))
    batch = int(fixed.get("batch_size", doc["batch_size"]))
    data, minari_ds = load_chunk_data(entry.dataset)
    spec = MODELS[algorithm]
    obs_mode, action_mode = normalization_modes(algorithm)
    bc = {"algorithm": algorithm, "obs_dim": int(data.obs.shape[1]), "act_dim": int(data.actions.shape[1]),
          "chunk_size": int(params["chunk_size"]), "action_horizon": int(params["action_horizon"]),
          "obs_mode": obs_mode, "action_mode": action_mode, "model": choice.sizes,
          "normalizer": data.normalizer.to_dict(),
          **{k: params[k] for k in spec.get("model_fields", ())}}
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = build_model(bc).to(torch.device(where)).train()
    obs_steps = int(getattr(net, "obs_steps", 1))  # VQ-BeT's GPT reads a history
    every = bool(getattr(net, "supervise_history", False))
    ema = EMA.from_config(net, choice.training.get("ema")) if spec.get("ema") else None
    betas, eps = tuple(doc["optimizer"]["betas"]), float(doc["optimizer"]["eps"])
    plan, stages = optimizer_plan(algorithm, net, params, n_steps, kind)
    optimizers, schedulers = {}, {}
    for name, o in plan.items():
        optimizers[name] = torch.optim.AdamW(o["params"], lr=o["lr"], betas=betas, eps=eps,
                                             weight_decay=float(params["weight_decay"]))
        if o["steps"] > 0:
            schedulers[name] = make_scheduler(optimizers[name], kind, o["steps"], o["warmup_steps"])
    metrics: list[tuple[int, dict[str, Any]]] = []
    log_every = max(1, n_steps // 20)
    t0 = time.perf_counter()
    bar = _bar(show_progress, n_steps, f"{algorithm} on {entry.dataset}")
    step, diverged = 0, False
    for stage, k, names in stages:
        for _ in range(k):
            step += 1
            obs, chunk, mask = (torch.as_tensor(x).to(where) for x in data.sample(
                rng, batch, bc["chunk_size"], action_mode, obs_mode, obs_steps, every))
            loss, parts = net.loss(obs, chunk, mask, params, stage=stage)
            if not math.isfinite(float(loss.detach())):
                metrics.append((step, {"loss": float(loss.detach()), **parts}))
                diverged = True
                break
            net.zero_grad(set_to_none=True)
            loss.backward()
            lrs = {}
            for name in names:
                lrs[f"lr_{name}"] = float(optimizers[name].param_groups[0]["lr"])
                torch.nn.utils.clip_grad_norm_(plan[name]["params"], float(params["grad_clip"]))
                optimizers[name].step()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # torch's notes on chained-scheduler step order
                    schedulers[name].step()
            if ema is not None:
                ema.update(net)
            if step % log_every == 0 or step == n_steps:
                metrics.append((step, {"loss": float(loss.detach()), "stage": stage, **parts, **lrs,
                                       "elapsed_s": time.perf_counter() - t0}))
            if bar is not None:
                bar.update(1)
        if diverged:
            break
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    net.eval()
    schedule = {"kind": kind,
                "optimizers": {n: {"steps": int(o["steps"]), "warmup_steps": int(o["warmup_steps"]),
                                   "learning_rate": float(o["lr"])} for n, o in plan.items()},
                "stages": [{"name": s, "steps": k, "optimizers": names} for s, k, names in stages]}
    extra: dict[str, Any] = {"model_sizes": choice.sizes, "model_preset": choice.preset,
                             "schedule": schedule}
    if clamped:
        extra["clamped"] = clamped
    if ema is not None:  # the EMA weights are exported, evaluated and loaded
        extra["ema"] = ema.describe()
    if hasattr(net, "cluster_size"):
        extra["codebook"] = _codebook_state(net)
    meta = minari_ds.storage.metadata
    hp = {**params, "batch_size": batch, "schedule": kind,
          **({"model": fixed["model"]} if "model" in fixed else {})}
    return TrainedRun(algorithm=algorithm, dataset=entry.dataset,
                      algo=ChunkedTrained(algorithm, ema.model if ema else net, bc,
                                          online=net if ema else None),
                      data=data, hyperparameters=hp,
                      seed=seed, gradient_steps=n_steps, wall_time_s=wall,
                      dataset_sha256=content_sha256(minari_ds), env_spec=meta.get("env_spec"),
                      eval_env_spec=meta.get("eval_env_spec"),
                      extra=extra, fit_metrics=metrics, device=where)


def _codebook_state(net: Any) -> dict[str, Any]:
    """Codebook usage per level at the end of training, from the codebooks' EMA counts.

    ``codes_in_use``: the fraction of codes holding at least 1% of the assignments;
    ``perplexity``: ``exp(entropy)`` of the counts (1 = one code, ``n_codes`` = uniform).
    """
    out: dict[str, Any] = {"levels": []}
    for counts in net.cluster_size.detach().double():
        p = counts / counts.sum()
        entropy = float(-(p[p > 0] * p[p > 0].log()).sum())
        out["levels"].append({"codes_in_use": float((p >= 0.01).double().mean()),
                              "perplexity": math.exp(entropy)})
    return out


def _bar(show: bool, total: int, desc: str) -> Any:
    if not show:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step")
