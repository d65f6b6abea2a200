"""VQ-BeT (Lee et al. 2024), for state observations, in three stages (the study's order).

With ``N`` gradient steps, ``V = int(vqvae_step_ratio · N)`` and ``G = N − V``:

**Stage ``vqvae``** (``V`` steps): a residual VQ-VAE over action chunks. An MLP encodes the
flattened chunk ``(B, H·A)`` to a latent ``(B, embed_dim)``; ``n_levels`` codebooks of
``n_codes`` vectors quantize it residually (level 1 the *primary* code, level 2 the
*secondary*); an MLP decodes the sum. Loss: masked L1 reconstruction + ``commitment_weight`` ×
commitment. The encoder learns by the straight-through estimator; the **codebooks learn by EMA
k-means** (decay ``decay``, Laplace-smoothed counts), and a code whose EMA count falls below
``dead_code_threshold`` is re-initialised from a random latent of the batch, so codes stay in
use. (The study's codebooks get no gradient and no update: they stay at their random init.)
The batch's code usage per level (fraction of codes used, perplexity) is reported.

**Stage ``prior``** (``G // 2`` steps): the VQ-VAE is frozen. The observation model — an MLP
over the current observation (the study's), or a small GPT (pre-norm causal transformer) over
the last ``n_obs_steps`` observations (LeRobot's layout) — feeds a bin head that predicts a code
per level (focal loss with ``focal_gamma``, weighted ``primary_code_weight`` /
``secondary_code_weight``) and an offset head that predicts a continuous correction added to the
decoded chunk (L1 to the residual the codes leave, ``offset_loss_weight``), given the codes.
With a history every position is supervised with the chunk that starts there (positions
before the episode's start are masked out).

**Stage ``offset``** (``G − G // 2`` steps): only the offset head trains.

Optimizers (the trainer's): ``vqvae`` (encoder + decoder), ``bin`` (observation model + bin
head, ``learning_rate``), ``offset`` (offset head, ``offset_learning_rate``); each has its own
LR schedule, advanced only when it steps.

Inference: the most likely code per level (deterministic), or each level's code sampled from
``softmax(logits / temperature)`` with the row's generator (levels independent given the
observation features), decoded, plus the offset.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["VQBeTModel", "ObsGPT", "focal_loss"]

_ACTIVATIONS = {"gelu": nn.GELU, "relu": nn.ReLU}


def _mlp(sizes: Sequence[int], activation: str = "gelu") -> nn.Sequential:
    """Linear layers ``sizes[0] → … → sizes[-1]`` with ``activation`` between them."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(_ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float,
               weight: torch.Tensor | None = None) -> torch.Tensor:
    """Focal loss ``−(1 − p_t)^γ log p_t`` over class logits ``(B, K)``, targets ``(B,)``.

    The mean over rows, or with ``weight (B,)`` (0/1 row validity) the weighted mean.
    """
    logp = F.log_softmax(logits, dim=-1).gather(1, target[:, None])[:, 0]
    per_row = -((1 - logp.exp()) ** gamma) * logp
    if weight is None:
        return per_row.mean()
    return (per_row * weight).sum() / weight.sum().clamp_min(1.0)


class ObsGPT(nn.Module):
    """Causal transformer over an observation history ``(B, T, D)`` → features ``(B, dim)``.

    Linear token embedding plus a learned position embedding, ``layers`` pre-norm blocks
    (``heads`` heads, 4× MLP, GELU, dropout 0.1) under a causal mask, a final LayerNorm.
    ``all_positions=True`` returns every position's features ``(B, T, dim)`` (position ``t``
    sees observations ``0 … t`` only).
    """

    def __init__(self, obs_dim: int, steps: int, dim: int, layers: int, heads: int):
        super().__init__()
        self.embed = nn.Linear(obs_dim, dim)
        self.pos = nn.Parameter(torch.zeros(1, steps, dim))
        block = nn.TransformerEncoderLayer(dim, heads, 4 * dim, 0.1, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(block, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        self.register_buffer("causal", torch.triu(torch.full((steps, steps), float("-inf")), 1),
                             persistent=False)

    def forward(self, obs: torch.Tensor, all_positions: bool = False) -> torch.Tensor:
        """Features of the last position ``(B, dim)``, or of every one ``(B, T, dim)``."""
        t = obs.shape[1]
        h = self.norm(self.blocks(self.embed(obs) + self.pos[:, :t], mask=self.causal[:t, :t]))
        return h if all_positions else h[:, -1]


class VQBeTModel(nn.Module):
    """Residual VQ-VAE + observation model + heads.

    Shapes: chunks ``(B, H, A)``; observations ``(B, D)``, or ``(B, n_obs_steps, D)`` for the GPT.
    In training with a history, chunks ``(B, T, H, A)`` and masks ``(B, T, H)`` (one per
    history position; :meth:`ChunkData.at` with ``all_positions``).

    Args:
        obs_dim, act_dim, chunk_size: sizes.
        n_codes, n_levels, embed_dim, vae_hidden, obs_hidden, decay: model sizes (presets in
            ``manifests/study/vqbet.json``); ``decay`` of the codebooks' EMA.
        obs_model: ``"mlp"`` (``Linear(D, obs_hidden)``–act–``Linear(obs_hidden, obs_hidden)``
            on the current observation, the study's) or ``"gpt"``.
        n_obs_steps, gpt_layers, gpt_heads: the GPT's history length, depth and heads (width
            ``obs_hidden``).
        head_hidden: hidden widths of the bin and offset head MLPs (the study's ``[1024,
            1024]``); None: the layout of earlier artifacts (a linear bin head per level, an
            offset MLP with one ``obs_hidden`` hidden layer).
        activation: ``"gelu"`` (earlier artifacts) or ``"relu"`` (the study's) in every MLP.
        temperature: softmax temperature of sampled codes (study 1.0, LeRobot 0.1).
        dead_code_threshold: EMA count below which a code is re-initialised (0: never).

    Attributes:
        stochastic_mode: what ``predict`` with generators samples (the policy reports it).
    """

    stochastic_mode = "codes sampled from each level's softmax(logits / temperature), per episode generator"

    def __init__(self, obs_dim: int, act_dim: int, chunk_size: int, *, n_codes: int, n_levels: int,
                 embed_dim: int, vae_hidden: int, obs_hidden: int, decay: float,
                 obs_model: str = "mlp", n_obs_steps: int = 1, gpt_layers: int = 2, gpt_heads: int = 4,
                 head_hidden: Sequence[int] | None = None, activation: str = "gelu",
                 temperature: float = 1.0, dead_code_threshold: float = 0.0):
        super().__init__()
        if obs_model not in ("gpt", "mlp") or n_obs_steps < 1 or (obs_model == "mlp" and n_obs_steps != 1):
            raise ValueError(f"obs_model {obs_model!r} with n_obs_steps {n_obs_steps}: valid are "
                             "'gpt' with n_obs_steps >= 1 or 'mlp' with n_obs_steps 1")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation {activation!r}; valid: {sorted(_ACTIVATIONS)}")
        if not float(temperature) > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        #: observation history length the policy and the sampler feed (1: ``(B, D)`` input).
        self.obs_steps = n_obs_steps
        self.obs_model = obs_model
        self.temperature, self.dead_code_threshold = float(temperature), float(dead_code_threshold)
        flat = chunk_size * act_dim
        self.chunk_size, self.act_dim, self.n_levels, self.n_codes = chunk_size, act_dim, n_levels, n_codes
        self.decay = decay
        self.encoder = _mlp([flat, vae_hidden, vae_hidden, embed_dim], activation)
        self.decoder = _mlp([embed_dim, vae_hidden, vae_hidden, flat], activation)
        self.register_buffer("codebooks", torch.randn(n_levels, n_codes, embed_dim) * 0.1)
        self.register_buffer("cluster_size", torch.ones(n_levels, n_codes))
        self.register_buffer("embed_sum", self.codebooks.clone())
        self.obs_net = (ObsGPT(obs_dim, n_obs_steps, obs_hidden, gpt_layers, gpt_heads)
                        if obs_model == "gpt" else _mlp([obs_dim, obs_hidden, obs_hidden], activation))
        codes_in = n_levels * n_codes
        if head_hidden is None:
            self.code_heads = nn.ModuleList([nn.Linear(obs_hidden, n_codes) for _ in range(n_levels)])
            self.offset_head = _mlp([obs_hidden + codes_in, obs_hidden, flat], activation)
        else:
            self.bin_head = _mlp([obs_hidden, *head_hidden, codes_in], activation)
            self.offset_head = _mlp([obs_hidden + codes_in, *head_hidden, flat], activation)

    @property
    def supervise_history(self) -> bool:
        """True: training batches carry a chunk per history position (a GPT over > 1 steps)."""
        return self.obs_model == "gpt" and self.obs_steps > 1

    # -- stage 1 -------------------------------------------------------------------------
    def quantize(self, z: torch.Tensor, update: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Residual quantization of ``z (B, E)``: ``(quantized sum, codes (B, L), commit loss)``.

        ``update``: EMA-update the codebooks (and re-initialise dead codes) from this batch.
        """
        residual, total, codes, commit = z, torch.zeros_like(z), [], z.new_zeros(())
        for lvl in range(self.n_levels):
            book = self.codebooks[lvl]
            idx = torch.cdist(residual.detach(), book).argmin(dim=-1)
            q = book[idx]
            commit = commit + F.mse_loss(residual, q.detach())
            if update:
                self._ema_update(lvl, residual.detach(), idx)
            codes.append(idx)
            total = total + q
            residual = residual - q.detach()
        return total, torch.stack(codes, dim=1), commit

    @torch.no_grad()
    def _ema_update(self, lvl: int, x: torch.Tensor, idx: torch.Tensor) -> None:
        onehot = F.one_hot(idx, self.n_codes).type_as(x)
        self.cluster_size[lvl].mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
        self.embed_sum[lvl].mul_(self.decay).add_(onehot.t() @ x, alpha=1 - self.decay)
        if self.dead_code_threshold > 0:
            dead = self.cluster_size[lvl] < self.dead_code_threshold
            n_dead = int(dead.sum())
            if n_dead:  # torch's global generator: seeded by the trainer
                pick = torch.randint(0, x.shape[0], (n_dead,), device=x.device)
                self.embed_sum[lvl][dead] = x[pick]
                self.cluster_size[lvl][dead] = 1.0
        n = self.cluster_size[lvl].sum()
        size = (self.cluster_size[lvl] + 1e-5) / (n + self.n_codes * 1e-5) * n
        self.codebooks[lvl].copy_(self.embed_sum[lvl] / size[:, None])

    def code_usage(self, codes: torch.Tensor) -> dict[str, float]:
        """Per level, the batch's code usage: fraction of codes used, perplexity.

        From ``codes (B, L)``: ``codes_used_l<level>`` (the fraction of ``n_codes`` chosen at
        least once) and ``perplexity_l<level>`` (``exp(entropy)`` of their histogram: 1 = one
        code, ``n_codes`` = uniform).
        """
        out = {}
        for lvl in range(self.n_levels):
            counts = torch.bincount(codes[:, lvl], minlength=self.n_codes).float()
            p = counts / counts.sum().clamp_min(1.0)
            entropy = -(p[p > 0] * p[p > 0].log()).sum()
            out[f"codes_used_l{lvl}"] = float((counts > 0).float().mean())
            out[f"perplexity_l{lvl}"] = float(entropy.exp())
        return out

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """Chunks ``(B, H, A)`` decoded from codes ``(B, L)``."""
        q = sum(self.codebooks[lvl][codes[:, lvl]] for lvl in range(self.n_levels))
        return self.decoder(q).view(-1, self.chunk_size, self.act_dim)

    def vae_loss(self, chunk: torch.Tensor, mask: torch.Tensor,
                 hp: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Masked L1 reconstruction + ``commitment_weight`` × commitment, and code usage.

        In training mode the codebooks are EMA-updated. A ``(B, T, H, A)`` batch uses its last
        position only.
        """
        if chunk.dim() == 4:
            chunk, mask = chunk[:, -1], mask[:, -1]
        z = self.encoder(chunk.flatten(1))
        q, codes, commit = self.quantize(z, update=self.training)
        z_q = z + (q - z).detach()  # straight-through
        recon = self.decoder(z_q).view_as(chunk)
        m = mask[..., None]
        l1 = ((recon - chunk).abs() * m).sum() / (m.sum() * chunk.shape[-1]).clamp_min(1.0)
        loss = l1 + float(hp.get("commitment_weight", 0.25)) * commit
        return loss, {"recon_l1": float(l1.detach()), "commit": float(commit.detach()),
                      **self.code_usage(codes)}

    # -- stages 2 and 3 ------------------------------------------------------------------
    def features(self, obs: torch.Tensor, all_positions: bool = False) -> torch.Tensor:
        """Observation features ``(B, obs_hidden)`` (``(B, T, obs_hidden)`` with ``all_positions``)."""
        if self.obs_model == "gpt":
            if obs.dim() == 2:  # one observation: an episode's start (that observation repeated)
                obs = obs[:, None].expand(-1, self.obs_steps, -1)
            return self.obs_net(obs, all_positions=all_positions)
        return self.obs_net(obs)

    def logits(self, h: torch.Tensor) -> list[torch.Tensor]:
        """Per level, code logits ``(B, n_codes)`` from features ``h (B, obs_hidden)``."""
        if hasattr(self, "bin_head"):
            return list(self.bin_head(h).view(h.shape[0], self.n_levels, self.n_codes).unbind(1))
        return [head(h) for head in self.code_heads]

    def bin_parameters(self) -> list[nn.Parameter]:
        """The ``bin`` optimizer's parameters: the observation model and the bin head."""
        head = self.bin_head if hasattr(self, "bin_head") else self.code_heads
        return [*self.obs_net.parameters(), *head.parameters()]

    def _offset(self, h: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        onehots = [F.one_hot(codes[:, lvl], self.n_codes).float() for lvl in range(self.n_levels)]
        return self.offset_head(torch.cat([h, *onehots], dim=-1)).view(-1, self.chunk_size, self.act_dim)

    def prior_loss(self, obs: torch.Tensor, chunk: torch.Tensor, mask: torch.Tensor,
                   hp: dict[str, Any], codes_too: bool = True) -> tuple[torch.Tensor, dict[str, float]]:
        """Focal code losses + ``offset_loss_weight`` × masked offset L1.

        ``codes_too=False`` (stage ``offset``): the offset term only, features without gradient.

        Shapes: ``obs (B, D)``/``(B, T, D)`` with ``chunk (B, H, A)``, or with a history
        ``chunk (B, T, H, A)`` and ``mask (B, T, H)``: every position supervised, a position
        whose mask is all 0 (before its episode) left out.
        """
        every = chunk.dim() == 4
        with torch.set_grad_enabled(codes_too and torch.is_grad_enabled()):
            h = self.features(obs, all_positions=every)
        if every:
            h, chunk, mask = h.flatten(0, 1), chunk.flatten(0, 1), mask.flatten(0, 1)
        valid = mask[:, 0]  # a chunk's first step is in its episode iff its position is
        with torch.no_grad():
            _, codes, _ = self.quantize(self.encoder(chunk.flatten(1)), update=False)
            residual = chunk - self.decode_codes(codes)
        m = mask[..., None]
        err = (self._offset(h, codes) - residual).abs() * m
        l1 = err.sum() / (m.sum() * chunk.shape[-1]).clamp_min(1.0)
        loss = float(hp.get("offset_loss_weight", 1.0)) * l1
        parts = {"offset_l1": float(l1.detach())}
        if codes_too:
            gamma = float(hp.get("focal_gamma", 2.0))
            weights = [float(hp.get("primary_code_weight", 5.0)), float(hp.get("secondary_code_weight", 0.5))]
            logits = self.logits(h)
            code_loss = sum(weights[min(lvl, 1)] * focal_loss(logits[lvl], codes[:, lvl], gamma, valid)
                            for lvl in range(self.n_levels))
            loss = loss + code_loss
            parts["code"] = float(code_loss.detach())
        return loss, parts

    # -- the trainer's interface ---------------------------------------------------------
    def training_plan(self, hp: dict[str, Any], n_steps: int) -> dict[str, Any]:
        """The three stages and their optimizers (see the module docstring).

        Returns:
            ``{"optimizers": {name: {"params", "lr", "steps"}}, "stages": [(name, steps,
            [optimizer names])]}``; ``steps`` of an optimizer = the steps it takes in all.
        """
        n = int(n_steps)
        v = int(float(hp.get("vqvae_step_ratio", 0.25)) * n)
        v = max(1, min(v, n - 1)) if n > 1 else 1
        g = n - v
        lr, off_lr = float(hp["learning_rate"]), float(hp.get("offset_learning_rate", hp["learning_rate"]))
        return {"optimizers": {
                    "vqvae": {"params": [*self.encoder.parameters(), *self.decoder.parameters()],
                              "lr": lr, "steps": v},
                    "bin": {"params": self.bin_parameters(), "lr": lr, "steps": g // 2},
                    "offset": {"params": list(self.offset_head.parameters()), "lr": off_lr, "steps": g}},
                "stages": [("vqvae", v, ["vqvae"]), ("prior", g // 2, ["bin", "offset"]),
                           ("offset", g - g // 2, ["offset"])]}

    def loss(self, obs: torch.Tensor, chunk: torch.Tensor, mask: torch.Tensor, hp: dict[str, Any],
             stage: str = "prior") -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of a training stage (``vqvae``, ``prior`` or ``offset``)."""
        if stage == "vqvae":
            return self.vae_loss(chunk, mask, hp)
        return self.prior_loss(obs, chunk, mask, hp, codes_too=stage != "offset")

    @torch.no_grad()
    def sample_codes(self, logits: Sequence[torch.Tensor],
                     generators: Sequence[torch.Generator | None] | None = None) -> torch.Tensor:
        """Codes ``(B, L)`` from per-level logits ``(B, n_codes)``.

        Argmax per level, or for each row with a generator each level's code drawn from
        ``softmax(logits / temperature)`` with it.
        """
        codes = torch.stack([lg.argmax(dim=-1) for lg in logits], dim=1)
        for j, gen in enumerate(generators or ()):
            if gen is None:
                continue
            for lvl, lg in enumerate(logits):
                probs = torch.softmax(lg[j] / self.temperature, dim=-1).to(gen.device)
                codes[j, lvl] = torch.multinomial(probs, 1, generator=gen)[0].to(codes.device)
        return codes

    @torch.no_grad()
    def predict(self, obs: torch.Tensor,
                generators: Sequence[torch.Generator | None] | None = None) -> torch.Tensor:
        """Chunks ``(B, H, A)``: a code per level, decoded, plus the offset.

        Args:
            obs: ``(B, n_obs_steps, D)`` histories, or ``(B, D)``.
            generators: per row, the generator its codes are sampled with; a None row, or
                ``generators=None``, takes the most likely codes.
        """
        h = self.features(obs)
        codes = self.sample_codes(self.logits(h), generators)
        return self.decode_codes(codes) + self._offset(h, codes)
