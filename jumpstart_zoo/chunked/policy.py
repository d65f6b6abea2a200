"""The stateful, batch-first policy of every chunked algorithm.

Each row of the batch (one sub-env of the vectorized harness) keeps a queue of planned actions.
A row whose queue is empty is re-planned — all such rows in one forward pass — and the first
``action_horizon`` actions of its new chunk are queued; every ``act`` pops one action per row.
``reset(mask)`` empties the queues of the rows whose episode ended, so a new episode always starts
with a fresh plan.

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
    """Wraps a chunked model: ``predict(obs, generator) -> (B, H, A)`` in model space.

    ``obs`` is ``(B, D)``, or ``(B, model.obs_steps, D)`` for a model that reads a history.

    Args:
        model: the built model, in eval mode.
        config: the artifact's config.json.
    """

    stateful = True

    def __init__(self, model: Any, config: dict[str, Any], *, policy_id: str | None = None,
                 files: dict[str, str] | None = None):
        super().__init__(config, policy_id=policy_id, files=files)
        import torch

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
        self._generator = torch.Generator().manual_seed(0)

    def seed(self, seed: int) -> None:
        """Seed the model's sampler (Diffusion Policy's noise); ACT's inference is deterministic."""
        self._generator.manual_seed(int(seed))

    def reset(self, mask: Any = None) -> None:
        """Forget the plans of all rows, or of the rows where ``mask`` is True."""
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

    def _plan(self, x: np.ndarray) -> np.ndarray:
        """Chunks ``(B, H, A)`` in action units for model-space inputs (see :meth:`_observe`)."""
        import torch

        x = torch.as_tensor(x)
        with torch.no_grad():
            out = self.model.predict(x, generator=self._generator).cpu().numpy()
        return self.normalizer.unactions(out, self.action_mode)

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
            return self._act_ensembled(x)
        need = [i for i in range(b) if not self._queues[i]]
        if need:
            chunks = self._plan(x[need])
            for row, chunk in zip(need, chunks, strict=True):
                self._queues[row].extend(chunk[: self.action_horizon])
        out = np.stack([q.popleft() for q in self._queues])
        return np.clip(out, self._low, self._high).astype(np.float32)

    def _act_ensembled(self, x: np.ndarray) -> np.ndarray:
        chunks = self._plan(x)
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
