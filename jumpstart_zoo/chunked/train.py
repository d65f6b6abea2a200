"""Training loop of the chunked policies (native torch, CPU), returning a ``TrainedRun``.

Same contract as the d3rlpy path (:func:`jumpstart_zoo.train.d3rlpy_run.train`): study
hyperparameters validated first (names, types, ranges, and the chunking constraints such as
``action_horizon <= chunk_size``), so bad input fails before any training; every random draw
seeded; the result exports through the ``chunked`` backend. The optimizer is AdamW
(``learning_rate``, decoupled ``weight_decay``) with gradient-norm clipping (``grad_clip``).
A non-finite loss stops the run early; the pipeline then refuses to publish it.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from .. import catalog
from ..datasets.minari_io import content_sha256
from ..errors import UnknownAlgorithm
from .backend import ChunkedTrained
from .base_models import MODELS, build_model, model_sizes
from .data import load_chunk_data
from .diffusion import EMA

__all__ = ["train_chunked", "CHUNKED_FIXED"]

#: Fixed (non-searched) settings a run may give: batch size and model sizes.
CHUNKED_FIXED = ("batch_size", "model")


def train_chunked(algorithm: str, dataset: str, *, n_steps: int, seed: int = 0,
                  hyperparameters: dict[str, Any] | None = None,
                  fixed: dict[str, Any] | None = None, show_progress: bool = False) -> Any:
    """Train a chunked algorithm on a continuous-action, state-observation dataset.

    Args:
        algorithm: ``act``, ``vqbet`` or ``diffusion``.
        dataset: catalog dataset (continuous actions, vector observations).
        n_steps: gradient steps.
        seed: seeds torch and the batch sampler.
        show_progress: a tqdm bar over gradient steps.
        hyperparameters: study hyperparameters (defaults from the model table fill the rest).
        fixed: ``batch_size`` (default 256) and ``model`` (``"default"`` = LeRobot's sizes,
            ``"small"``, or a dict of sizes).

    Returns:
        A :class:`~jumpstart_zoo.train.d3rlpy_run.TrainedRun` whose ``algo`` is a
        :class:`~jumpstart_zoo.chunked.backend.ChunkedTrained`.

    Raises:
        UnknownAlgorithm: not a chunked algorithm, or a dataset it cannot handle.
        HyperparameterError: a bad hyperparameter or combination.
        ValueError: ``n_steps`` < 1, an unknown fixed setting.
    """
    import torch

    from ..train.d3rlpy_run import TrainedRun
    from ..train.hyperparameters import check_constraints, validate

    if algorithm not in MODELS:
        raise UnknownAlgorithm(algorithm, sorted(MODELS), reason="not a chunked algorithm")
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    fixed = dict(fixed or {})
    unknown = sorted(set(fixed) - set(CHUNKED_FIXED))
    if unknown:
        raise ValueError(f"unknown fixed setting(s) {unknown} for {algorithm}; valid: {list(CHUNKED_FIXED)}")
    entry = catalog.get(dataset)
    params = {**MODELS[algorithm]["hyperparameters"], **validate(algorithm, entry.action_space,
                                                                 hyperparameters or {})}
    check_constraints(algorithm, params)
    sizes = model_sizes(algorithm, fixed.get("model"))
    batch = int(fixed.get("batch_size", 256))
    data, minari_ds = load_chunk_data(entry.dataset)
    spec = MODELS[algorithm]
    bc = {"algorithm": algorithm, "obs_dim": int(data.obs.shape[1]), "act_dim": int(data.actions.shape[1]),
          "chunk_size": int(params["chunk_size"]), "action_horizon": int(params["action_horizon"]),
          "obs_mode": spec["obs_mode"], "action_mode": spec["action_mode"], "model": sizes,
          "normalizer": data.normalizer.to_dict(),
          **{k: params[k] for k in spec.get("model_fields", ())}}
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = build_model(bc).train()
    obs_steps = int(getattr(net, "obs_steps", 1))  # VQ-BeT's GPT reads a history
    ema = EMA(net) if spec.get("ema") else None
    # One stage (all parameters, learning_rate) unless the model defines its own (VQ-BeT).
    stages = (net.stages(params, n_steps) if hasattr(net, "stages") else
              [("train", n_steps, [{"params": list(net.parameters()),
                                    "lr": float(params["learning_rate"])}])])
    metrics: list[tuple[int, dict[str, float]]] = []
    every = max(1, n_steps // 20)
    t0 = time.perf_counter()
    bar = _bar(show_progress, n_steps, f"{algorithm} on {entry.dataset}")
    step, diverged = 0, False
    for name, k, groups in stages:
        opt = torch.optim.AdamW(groups, weight_decay=float(params["weight_decay"]))
        trained = [p for g in groups for p in g["params"]]
        for _ in range(k):
            step += 1
            obs, chunk, mask = (torch.as_tensor(x) for x in data.sample(
                rng, batch, bc["chunk_size"], bc["action_mode"], bc["obs_mode"], obs_steps))
            loss, parts = net.loss(obs, chunk, mask, params, stage=name)
            if not math.isfinite(float(loss.detach())):
                metrics.append((step, {"loss": float(loss.detach()), **parts}))
                diverged = True
                break
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trained, float(params["grad_clip"]))
            opt.step()
            if ema is not None:
                ema.update(net)
            if step % every == 0 or step == n_steps:
                metrics.append((step, {"loss": float(loss.detach()), "stage": name, **parts}))
            if bar is not None:
                bar.update(1)
        if diverged:
            break
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    net.eval()
    extra: dict[str, Any] = {"model_sizes": sizes}
    if ema is not None:  # the EMA weights are exported, evaluated and loaded
        extra["ema"] = {"power": ema.power, "max_decay": ema.max_decay, "updates": ema.step}
    meta = minari_ds.storage.metadata
    hp = {**params, "batch_size": batch, **({"model": fixed["model"]} if "model" in fixed else {})}
    return TrainedRun(algorithm=algorithm, dataset=entry.dataset,
                      algo=ChunkedTrained(algorithm, ema.model if ema else net, bc), data=data,
                      hyperparameters=hp,
                      seed=seed, gradient_steps=n_steps, wall_time_s=wall,
                      dataset_sha256=content_sha256(minari_ds), env_spec=meta.get("env_spec"),
                      eval_env_spec=meta.get("eval_env_spec"),
                      extra=extra, fit_metrics=metrics)


def _bar(show: bool, total: int, desc: str) -> Any:
    if not show:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step")
