"""The stateful, batch-first policy of every chunked algorithm.

Each row of the batch (one sub-env of the vectorized harness) keeps a queue of planned actions.
A row whose queue is empty is re-planned — all such rows in one forward pass — and the first
``action_horizon`` actions of its new chunk are queued; every ``act`` pops one action per row.
``reset(mask)`` empties the queues of the rows whose episode ended, so a new episode always starts
with a fresh plan.

``deterministic`` (see :meth:`Policy.act`): a model with a sampler (``model.stochastic_mode``:
Diffusion Policy's initial noise, VQ-BeT's codes) gets, with ``deterministic=False``, one
generator per re-planned row — its episode's own (:class:`~jumpstart_zoo.policy.RowGenerators`),
so a plan never depends on the other rows — and with ``deterministic=True`` none (VQ-BeT: the
most likely codes), unless sampling is its only mode (``model.always_samples``: Diffusion
Policy, whose deterministic actions are thus reproducible per episode too). ACT has no
sampler: its latent is the prior's mean in both modes.

A model that reads an observation history (``model.obs_steps`` > 1: VQ-BeT's GPT) gets, per row,
the last ``obs_steps`` normalized observations, updated on every ``act``; at the start of an
episode the first observation is repeated, exactly as the training sampler pads histories.

ACT's optional *temporal ensembling* (``inference.temporal_ensemble_coeff`` = m, with
``action_horizon`` 1): every step each row predicts a new chunk, and the action executed at
time t averages every earlier chunk's prediction for t with weights ``exp(-m·i)``, i = 0 for the
oldest prediction (the paper's scheme).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from ..errors import SpaceMismatchError
from ..policy import Policy
from .data import Normalizer

__all__ = ["ChunkedPolicy"]


class ChunkedPolicy(Policy):
    """Wraps a chunked model: ``predict(obs) -> (B, H, A)`` in model space.

    ``obs`` is ``(B, D)``, or ``(B, model.obs_steps, D)`` for a model that reads a history. A
    model with a ``stochastic_mode`` also takes ``predict(obs, generators=[one per row])``.

    Args:
        model: the built model, in eval mode.
        config: the artifact's config.json.
    """

    stateful = True

    def __init__(self, model: Any, config: dict[str, Any], *, policy_id: str | None = None,
                 files: dict[str, str] | None = None):
        super().__init__(config, policy_id=policy_id, files=files)
        bc = config["backend_config"]
        self.model = model
        self.normalizer = Normalizer.from_dict(bc["normalizer"])
        self.action_mode = bc["action_mode"]
        self.obs_mode = bc.get("obs_mode", "zscore")  # artifacts before obs_mode were all z-scored
        self.chunk_size = int(bc["chunk_size"])
        inference = config.get("inference") or {}
        self.action_horizon = int(inference.get("action_horizon", bc["action_horizon"]))
        self.ensemble_coeff = inference.get("temporal_ensemble_coeff")
        if self.ensemble_coeff is not None and self.action_horizon != 1:
            raise SpaceMismatchError(1, self.action_horizon,
                                     "temporal ensembling re-plans every step: action_horizon must be 1")
        low = np.asarray(config["action_space"]["low"], dtype=np.float32)
        high = np.asarray(config["action_space"]["high"], dtype=np.float32)
        self._low, self._high = low, high
        self._queues: list[deque[np.ndarray]] = []
        self._history: list[list[tuple[int, np.ndarray]]] = []
        self._t: list[int] = []
        self.obs_steps = int(getattr(model, "obs_steps", 1))
        self._obs_hist: list[deque[np.ndarray]] = []

    @property
    def stochastic_mode(self) -> str | None:
        """The model's sampler (Diffusion, VQ-BeT), or None (ACT)."""
        return getattr(self.model, "stochastic_mode", None)

    @property
    def no_stochastic_reason(self) -> str:
        """Why the model has no sampler."""
        if self.algorithm == "act":
            return "ACT decodes with the latent at the prior mean (0); it has no sampler"
        return f"the {self.algorithm} model has no sampler"

    def reset(self, mask: Any = None) -> None:
        """Forget the plans of all rows, or of the rows where ``mask`` is True."""
        super().reset(mask)
        if mask is None:
            self._queues, self._history, self._t, self._obs_hist = [], [], [], []
            return
        for i, flag in enumerate(np.asarray(mask, dtype=bool).reshape(-1)):
            if flag and i < len(self._queues):
                self._queues[i].clear()
                self._history[i] = []
                self._t[i] = 0
                self._obs_hist[i].clear()

    def _observe(self, obs: np.ndarray) -> np.ndarray:
        """Model-space inputs of every row: ``(B, D)``, or ``(B, obs_steps, D)`` histories."""
        x = self.normalizer.obs(obs.reshape(obs.shape[0], -1), self.obs_mode)
        if self.obs_steps == 1:
            return x
        for hist, row in zip(self._obs_hist, x, strict=True):
            if not hist:
                hist.extend([row] * self.obs_steps)
            else:
                hist.append(row)
        return np.stack([np.stack(h) for h in self._obs_hist])

    def _generators(self, rows: list[int], deterministic: bool) -> list[Any] | None:
        """The generators ``rows`` plan with; None: the model's deterministic plan."""
        always = bool(getattr(self.model, "always_samples", False))
        if self.stochastic_mode is None or (deterministic and not always):
            return None
        gens = self._rng.current()
        return [gens[r] for r in rows]

    def _plan(self, x: np.ndarray, generators: list[Any] | None = None) -> np.ndarray:
        """Chunks ``(B, H, A)`` in action units for model-space inputs (see :meth:`_observe`).

        ``generators``: per row of ``x``, the generator its chunk is sampled with (None for a
        row: the deterministic plan); None: every row's deterministic plan.
        """
        import torch

        t = torch.as_tensor(x).to(_model_device(self.model))
        with torch.no_grad():
            out = (self.model.predict(t) if generators is None
                   else self.model.predict(t, generators=generators))
        return self.normalizer.unactions(out.cpu().numpy(), self.action_mode)

    def _act(self, obs: np.ndarray, rewards: np.ndarray | None, deterministic: bool) -> np.ndarray:
        b = obs.shape[0]
        if not self._queues:
            self._queues = [deque() for _ in range(b)]
            self._history = [[] for _ in range(b)]
            self._t = [0] * b
            self._obs_hist = [deque(maxlen=self.obs_steps) for _ in range(b)]
        elif len(self._queues) != b:
            raise SpaceMismatchError(len(self._queues), b,
                                     "batch size changed mid-episode; call reset() first")
        x = self._observe(obs)
        if self.ensemble_coeff is not None:
            return self._act_ensembled(x, deterministic)
        need = [i for i in range(b) if not self._queues[i]]
        if need:
            gens = self._generators(need, deterministic)
            chunks = self._plan(x[need]) if gens is None else self._plan(x[need], gens)
            for row, chunk in zip(need, chunks, strict=True):
                self._queues[row].extend(chunk[: self.action_horizon])
        out = np.stack([q.popleft() for q in self._queues])
        return np.clip(out, self._low, self._high).astype(np.float32)

    def _act_ensembled(self, x: np.ndarray, deterministic: bool) -> np.ndarray:
        gens = self._generators(list(range(x.shape[0])), deterministic)
        chunks = self._plan(x) if gens is None else self._plan(x, gens)
        out = np.empty((x.shape[0], chunks.shape[-1]), dtype=np.float32)
        m = float(self.ensemble_coeff)
        for i, chunk in enumerate(chunks):
            t = self._t[i]
            hist = [(s, c) for s, c in self._history[i] if t - s < self.chunk_size]
            hist.append((t, chunk))
            preds = np.stack([c[t - s] for s, c in hist])  # oldest first
            w = np.exp(-m * np.arange(len(preds)))
            out[i] = (w[:, None] * preds).sum(0) / w.sum()
            self._history[i] = hist
            self._t[i] = t + 1
        return np.clip(out, self._low, self._high)


def _model_device(model: Any) -> Any:
    """The torch device of a model's parameters (CPU for a model without any)."""
    import torch

    for p in model.parameters():
        return p.device
    return torch.device("cpu")
