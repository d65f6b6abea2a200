"""Diffusion Policy (Chi et al. 2023), U-Net variant, for state observations.

- A 1-D temporal convolutional U-Net over the action chunk ``(B, A, H)``: per level two
  residual blocks (conv k=5 → GroupNorm → Mish, twice) whose first half is modulated by FiLM
  (per-channel scale and bias from the conditioning vector), then a stride-2 down-sampling
  conv; a middle of two residual blocks; the mirror up path with skip connections.
- Conditioning: the observation scaled to [-1, 1] on the data's range (LeRobot's min/max
  mapping) concatenated with a sinusoidal embedding of the diffusion step (through an MLP), as
  LeRobot's ``DiffusionConditionalUnet1d``. The scaling matters: FiLM applies Mish to this
  vector, and Mish is monotonic only above -1.2. With z-scored states the U-Net could not
  fit the pendulum expert's state → first-action map (RMS error of the sampled mean 0.037
  against 0.018 with [-1, 1] states, 1500 steps; the expert's state-driven action std is 0.08).
- Training: epsilon prediction, MSE over unmasked chunk steps; the ``squaredcos_cap_v2``
  (cosine) schedule with ``diffusion_steps`` steps; actions scaled to [-1, 1].
- Sampling: DDIM (η = 0) on ``inference_steps`` = n timesteps spaced from ``T − 1`` down to 0
  as the study's ``int(linspace(T − 1, 0, n + 1))`` with the last entry −1 (x₀):
  :func:`ddim_timesteps`. The predicted clean chunk is clipped to [-1, 1] at each step
  (LeRobot's ``clip_sample``; the study clamps only the output). Each row's initial noise is
  drawn fresh for every plan from that row's generator. Sampling is the model's only inference
  mode (:attr:`DiffusionModel.always_samples`): one fixed initial noise for every plan, a
  deterministic map from observation to chunk, scored 0.10 against 0.65 with fresh noise on
  the pendulum demo (1500 steps, 10 episodes).

The training loop keeps an EMA of the weights (:class:`EMA`; the study's preset: constant decay
0.995 every step; LeRobot's warm-up otherwise); the EMA weights are what is exported, evaluated
and loaded. (The study's code loses its EMA on reload: ``load_model`` copies in the online
weights.)
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

__all__ = ["DiffusionModel", "EMA", "check_ema_config", "cosine_alphas_cumprod", "ddim_timesteps"]


def ddim_timesteps(diffusion_steps: int, inference_steps: int) -> list[int]:
    """The ``n`` = ``inference_steps`` DDIM timesteps for a schedule of ``T`` = ``diffusion_steps``.

    ``int(linspace(T − 1, 0, n + 1))`` without its last entry (which the study sets to −1: the
    last step goes to x₀): the first timestep is ``T − 1``, and the list is strictly decreasing
    for every ``1 <= n <= T`` (spacing ``(T − 1)/n``; at ``n = T`` every step ``T − 1 … 0``).

    Raises:
        ValueError: ``n`` outside ``[1, T]``.
    """
    import numpy as np

    t, n = int(diffusion_steps), int(inference_steps)
    if not 1 <= n <= t:
        raise ValueError(f"inference_steps must be in [1, diffusion_steps={t}], got {n}")
    return [int(v) for v in np.linspace(t - 1, 0, n + 1).astype(np.int64)[:-1]]


def cosine_alphas_cumprod(steps: int, max_beta: float = 0.999) -> torch.Tensor:
    """ᾱ_t of the ``squaredcos_cap_v2`` schedule (Nichol & Dhariwal), ``(steps,)`` float64."""
    def f(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = [min(1 - f((i + 1) / steps) / f(i / steps), max_beta) for i in range(steps)]
    return torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float64), dim=0)


class _StepEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device)
                         / (half - 1))
        arg = t.float()[:, None] * freq[None]
        return self.mlp(torch.cat([arg.sin(), arg.cos()], dim=-1))


def _conv_block(cin: int, cout: int, k: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(groups, cout), nn.Mish())


class _ResBlock(nn.Module):
    """Two conv blocks; FiLM (scale, bias from the conditioning) after the first."""

    def __init__(self, cin: int, cout: int, cond_dim: int, k: int, groups: int):
        super().__init__()
        self.block1 = _conv_block(cin, cout, k, groups)
        self.block2 = _conv_block(cout, cout, k, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout))
        self.skip = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        h = self.block1(x) * scale + bias
        return self.block2(h) + self.skip(x)


class DiffusionModel(nn.Module):
    """Conditional 1-D U-Net + the noise schedule; shapes as in ACT (``(B, H, A)`` chunks).

    Args:
        obs_dim, act_dim, chunk_size: sizes; ``chunk_size`` must divide by 2^(levels-1).
        down_dims: channels per U-Net level.
        kernel_size, n_groups, step_embed_dim: conv kernel, GroupNorm groups, step embedding.
        diffusion_steps: training schedule length T.
        inference_steps: DDIM steps at inference (<= T; the trainer clamps it).

    Attributes:
        stochastic_mode: what ``predict`` with generators samples (the policy reports it).
        always_samples: True: the policy passes generators for deterministic actions too.
    """

    stochastic_mode = ("DDIM from fresh initial noise per plan, per episode generator "
                       "(Diffusion Policy samples under deterministic=True too)")
    always_samples = True

    def __init__(self, obs_dim: int, act_dim: int, chunk_size: int, *, down_dims: list[int],
                 kernel_size: int, n_groups: int, step_embed_dim: int, diffusion_steps: int,
                 inference_steps: int):
        super().__init__()
        if chunk_size % (2 ** (len(down_dims) - 1)):
            raise ValueError(f"chunk_size {chunk_size} must divide by 2^{len(down_dims) - 1} "
                             f"for a {len(down_dims)}-level U-Net")
        if inference_steps > diffusion_steps:
            raise ValueError(f"inference_steps {inference_steps} > diffusion_steps {diffusion_steps}")
        self.act_dim, self.chunk_size = act_dim, chunk_size
        self.diffusion_steps, self.inference_steps = diffusion_steps, inference_steps
        self.step_embed = _StepEmbedding(step_embed_dim)
        cond = step_embed_dim + obs_dim
        k, g = kernel_size, n_groups
        dims = [act_dim, *down_dims]
        self.down = nn.ModuleList()
        for i, (cin, cout) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(down_dims) - 1
            self.down.append(nn.ModuleList([_ResBlock(cin, cout, cond, k, g),
                                            _ResBlock(cout, cout, cond, k, g),
                                            nn.Identity() if last else nn.Conv1d(cout, cout, 3, 2, 1)]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([_ResBlock(mid, mid, cond, k, g), _ResBlock(mid, mid, cond, k, g)])
        self.up = nn.ModuleList()
        rev = list(reversed(down_dims))
        for cin, cout in zip(rev[:-1], rev[1:], strict=True):
            self.up.append(nn.ModuleList([_ResBlock(2 * cin, cout, cond, k, g),
                                          _ResBlock(cout, cout, cond, k, g),
                                          nn.ConvTranspose1d(cout, cout, 4, 2, 1)]))
        self.final = nn.Sequential(_conv_block(down_dims[0], down_dims[0], k, g),
                                   nn.Conv1d(down_dims[0], act_dim, 1))
        self.register_buffer("alphas_cumprod", cosine_alphas_cumprod(diffusion_steps).float(),
                             persistent=False)

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Predicted noise ``(B, H, A)`` for noisy chunks ``x (B, H, A)`` at steps ``t (B,)``."""
        cond = torch.cat([self.step_embed(t), obs], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for r1, r2, down in self.down:
            h = r2(r1(h, cond), cond)
            skips.append(h)
            h = down(h)
        for r in self.mid:
            h = r(h, cond)
        for r1, r2, up in self.up:
            h = r2(r1(torch.cat([h, skips.pop()], dim=1), cond), cond)
            h = up(h)
        return self.final(h).transpose(1, 2)

    def loss(self, obs: torch.Tensor, chunk: torch.Tensor, mask: torch.Tensor,
             hp: dict[str, Any], stage: str = "train") -> tuple[torch.Tensor, dict[str, float]]:
        """Masked epsilon-prediction MSE; returns ``(loss, {"mse"})``."""
        b = obs.shape[0]
        t = torch.randint(0, self.diffusion_steps, (b,), device=chunk.device)
        noise = torch.randn_like(chunk)
        ab = self.alphas_cumprod[t][:, None, None]
        noisy = ab.sqrt() * chunk + (1 - ab).sqrt() * noise
        m = mask[..., None]
        mse = (((self(noisy, t, obs) - noise) ** 2) * m).sum() / (m.sum() * chunk.shape[-1]).clamp_min(1.0)
        return mse, {"mse": float(mse.detach())}

    def __getstate__(self) -> dict[str, Any]:
        """Copies and pickles leave the traced U-Net behind (it is remade from the weights)."""
        state = self.__dict__.copy()
        state.pop("_traced", None)
        return state

    def _denoiser(self, x: torch.Tensor, obs: torch.Tensor) -> Any:
        """The U-Net for sampling: a TorchScript trace of :meth:`forward` in eval mode.

        The trace runs the same aten kernels on the same weights as :meth:`forward` (bit for
        bit: ``tests/test_chunked.py::test_diffusion_samples_the_same_with_the_traced_unet``)
        without Python's per-module overhead, which dominates at this size on a CPU: a
        ``small`` U-Net step on 10 rows took 8.3 against 13.6 ms of CPU. It is made once per
        weights, device and (row count, observation size) and made again when any parameter
        changed (``Tensor._version``), so a model trained further never samples with stale
        weights. In training mode (dropout-free, but a subclass could differ) the module itself
        is used.
        """
        if self.training:
            return self
        key = (x.device, tuple(x.shape[1:]), tuple(obs.shape[1:]),
               tuple(p._version for p in self.parameters()))
        cached = self.__dict__.get("_traced")
        if cached is None or cached[0] != key:
            t = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
            with torch.no_grad(), warnings.catch_warnings():
                # torch 2.13 (pinned) marks TorchScript deprecated; the trace is still exact, and
                # the test above would catch a release where it is not
                warnings.simplefilter("ignore", DeprecationWarning)
                traced = torch.jit.trace(self, (x, t, obs), check_trace=False)
            self.__dict__["_traced"] = (key, traced)  # not a submodule: never in the state dict
            cached = self.__dict__["_traced"]
        return cached[1]

    @torch.no_grad()
    def predict(self, obs: torch.Tensor,
                generators: Sequence[torch.Generator | None] | None = None) -> torch.Tensor:
        """DDIM (η = 0) samples ``(B, H, A)`` in [-1, 1] for conditioning ``obs (B, D)``.

        Args:
            obs: the scaled observations.
            generators: per row, the generator its initial noise is drawn from (None for a
                row: zeros, nothing drawn — a row whose chunk is discarded); None: torch's
                global generator for all rows.
        """
        b = obs.shape[0]
        steps = ddim_timesteps(self.diffusion_steps, self.inference_steps)
        shape = (self.chunk_size, self.act_dim)
        # The initial noise is drawn on the CPU (the rows' generators are CPU generators), then
        # moved: a plan's noise is the same whichever device the model runs on.
        if generators is None:
            x = torch.randn(b, *shape)
        else:
            x = torch.stack([torch.zeros(shape) if g is None else torch.randn(shape, generator=g)
                             for g in generators])
        x = x.to(obs.device)
        denoise = self._denoiser(x, obs)
        for i, t in enumerate(steps):
            eps = denoise(x, torch.full((b,), t, dtype=torch.long, device=obs.device), obs)
            ab = self.alphas_cumprod[t]
            prev = steps[i + 1] if i + 1 < len(steps) else -1
            ab_prev = self.alphas_cumprod[prev] if prev >= 0 else torch.tensor(1.0, device=obs.device)
            x0 = ((x - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1, 1)
            x = ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps
        return x


def check_ema_config(cfg: dict[str, Any] | None) -> dict[str, Any]:
    """A preset's ``ema`` entry, checked: keys among ``decay``, ``power``, ``max_decay``.

    Raises:
        InvalidOption: an unknown key, or not a dict.
    """
    from ..errors import InvalidOption

    valid = ["decay", "max_decay", "power"]
    if cfg is not None and not isinstance(cfg, dict):
        raise InvalidOption("ema", cfg, ["a dict with keys " + ", ".join(valid)])
    bad = sorted(set(cfg or {}) - set(valid))
    if bad:
        raise InvalidOption("ema setting", bad[0], valid)
    return dict(cfg or {})


class EMA:
    """Exponential moving average of a model's weights, updated after every optimizer step.

    Two rules: a constant ``decay`` (the study's: 0.995, no warm-up), or LeRobot's warm-up
    ``decay_t = min(1 − (1 + t)^−power, max_decay)`` (``power`` 0.75, ``max_decay`` 0.9999).
    Buffers are copied, not averaged.

    Args:
        model: the online model (deep-copied; the copy is what is exported).
        power, max_decay: the warm-up rule (used when ``decay`` is None).
        decay: a constant decay in [0, 1).
    """

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999,
                 decay: float | None = None):
        if decay is not None and not 0.0 <= float(decay) < 1.0:
            raise ValueError(f"EMA decay must be in [0, 1), got {decay}")
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0
        self.decay = None if decay is None else float(decay)

    @classmethod
    def from_config(cls, model: nn.Module, cfg: dict[str, Any] | None) -> EMA:
        """From a preset's ``ema`` entry: ``{"decay": d}`` or ``{"power": p, "max_decay": m}``.

        Raises:
            InvalidOption: an unknown key.
        """
        cfg = check_ema_config(cfg)
        return cls(model, power=float(cfg.get("power", 0.75)), max_decay=float(cfg.get("max_decay", 0.9999)),
                   decay=cfg.get("decay"))

    def describe(self) -> dict[str, Any]:
        """Provenance: the rule and the number of updates."""
        rule = ({"decay": self.decay} if self.decay is not None
                else {"power": self.power, "max_decay": self.max_decay})
        return {**rule, "updates": self.step}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Blend the current weights in; buffers are copied."""
        self.step += 1
        decay = (self.decay if self.decay is not None
                 else min(1 - (1 + self.step) ** -self.power, self.max_decay))
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            e.mul_(decay).add_(p.detach(), alpha=1 - decay)
        for e, b in zip(self.model.buffers(), model.buffers(), strict=True):
            e.copy_(b)
