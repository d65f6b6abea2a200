"""VQ-BeT (Lee et al. 2024), for state observations, in two stages.

**Stage 1** (the first ``vqvae_step_ratio`` of the budget): a residual VQ-VAE over action chunks.
An MLP encodes the flattened chunk; ``n_levels`` codebooks of ``n_codes`` vectors quantize it
residually (level 1 the *primary* code, level 2 the *secondary*); an MLP decodes the sum. The
codebooks learn by EMA k-means updates (decay 0.99, Laplace-smoothed counts), the encoder by the
straight-through estimator and the commitment loss (``commitment_weight``); reconstruction is
MSE over unmasked chunk steps.

**Stage 2**: the VQ-VAE is frozen. The observation model — a small GPT (pre-norm causal
transformer) over the last ``n_obs_steps`` observations, as LeRobot's, whose last step's output is
used; or, with ``obs_model="mlp"``, an MLP over the current observation — predicts a code per level
(focal loss with ``focal_gamma``, weighted ``primary_code_weight`` / ``secondary_code_weight``)
and a continuous offset added to the decoded chunk (L1 to the residual the codes leave,
``offset_loss_weight``); the offset head trains with its own ``offset_learning_rate``.

Inference: the most likely code per level, decoded, plus the offset. Stochastic inference
samples each level's code from its head's softmax (the levels' heads are independent given the
observation features), with the row's generator, as LeRobot samples codes.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["VQBeTModel", "VQBET_DEFAULTS", "VQBET_DEMO", "focal_loss"]

#: LeRobot-like sizes: 16 codes per level, 2 levels; a GPT of 8 layers, 8 heads, 512 wide over
#: 5 observations.
VQBET_DEFAULTS = {"n_codes": 16, "n_levels": 2, "embed_dim": 256, "vae_hidden": 128,
                  "obs_hidden": 512, "decay": 0.99, "obs_model": "gpt", "n_obs_steps": 5,
                  "gpt_layers": 8, "gpt_heads": 8}
VQBET_DEMO = {"n_codes": 16, "n_levels": 2, "embed_dim": 32, "vae_hidden": 128,
              "obs_hidden": 128, "decay": 0.99, "obs_model": "gpt", "n_obs_steps": 3,
              "gpt_layers": 2, "gpt_heads": 4}


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Mean focal loss ``−(1 − p_t)^γ log p_t`` over a batch of class logits ``(B, K)``."""
    logp = F.log_softmax(logits, dim=-1).gather(1, target[:, None])[:, 0]
    return (-((1 - logp.exp()) ** gamma) * logp).mean()


class ObsGPT(nn.Module):
    """Causal transformer over an observation history ``(B, T, D)`` → last step's features ``(B, dim)``.

    Linear token embedding plus a learned position embedding, ``layers`` pre-norm blocks
    (``heads`` heads, 4× MLP, GELU, dropout 0.1) under a causal mask, a final LayerNorm.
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

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        t = obs.shape[1]
        h = self.embed(obs) + self.pos[:, :t]
        return self.norm(self.blocks(h, mask=self.causal[:t, :t])[:, -1])


class VQBeTModel(nn.Module):
    """Residual VQ-VAE + observation model; chunks ``(B, H, A)``, observations ``(B, T, D)`` or ``(B, D)``.

    Args:
        obs_dim, act_dim, chunk_size: sizes.
        n_codes, n_levels, embed_dim, vae_hidden, obs_hidden, decay: model sizes
            (:data:`VQBET_DEFAULTS`); ``decay`` of the codebooks' EMA.
        obs_model: ``"gpt"`` (observations ``(B, n_obs_steps, D)``) or ``"mlp"`` (``(B, D)``,
            ``n_obs_steps`` 1; the model of artifacts written before the GPT existed).
        n_obs_steps, gpt_layers, gpt_heads: the GPT's history length, depth and heads (width
            ``obs_hidden``).

    Attributes:
        stochastic_mode: what ``predict`` with generators samples (the policy reports it).
    """

    stochastic_mode = "codes sampled from each level's softmax, per episode generator"

    def __init__(self, obs_dim: int, act_dim: int, chunk_size: int, *, n_codes: int, n_levels: int,
                 embed_dim: int, vae_hidden: int, obs_hidden: int, decay: float,
                 obs_model: str = "mlp", n_obs_steps: int = 1, gpt_layers: int = 2, gpt_heads: int = 4):
        super().__init__()
        if obs_model not in ("gpt", "mlp") or n_obs_steps < 1 or (obs_model == "mlp" and n_obs_steps != 1):
            raise ValueError(f"obs_model {obs_model!r} with n_obs_steps {n_obs_steps}: valid are "
                             "'gpt' with n_obs_steps >= 1 or 'mlp' with n_obs_steps 1")
        #: observation history length the policy and the sampler feed (1: ``(B, D)`` input).
        self.obs_steps = n_obs_steps
        self.obs_model = obs_model
        flat = chunk_size * act_dim
        self.chunk_size, self.act_dim, self.n_levels, self.decay = chunk_size, act_dim, n_levels, decay
        self.encoder = _mlp([flat, vae_hidden, vae_hidden, embed_dim])
        self.decoder = _mlp([embed_dim, vae_hidden, vae_hidden, flat])
        self.register_buffer("codebooks", torch.randn(n_levels, n_codes, embed_dim) * 0.1)
        self.register_buffer("cluster_size", torch.ones(n_levels, n_codes))
        self.register_buffer("embed_sum", self.codebooks.clone())
        self.obs_net = (ObsGPT(obs_dim, n_obs_steps, obs_hidden, gpt_layers, gpt_heads)
                        if obs_model == "gpt" else _mlp([obs_dim, obs_hidden, obs_hidden]))
        self.code_heads = nn.ModuleList([nn.Linear(obs_hidden, n_codes) for _ in range(n_levels)])
        self.offset_head = _mlp([obs_hidden + n_levels * n_codes, obs_hidden, flat])

    # -- stage 1 -------------------------------------------------------------------------
    def quantize(self, z: torch.Tensor, update: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Residual quantization of ``z (B, E)``: ``(quantized sum, codes (B, L), commit loss)``."""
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
        onehot = F.one_hot(idx, self.codebooks.shape[1]).type_as(x)
        self.cluster_size[lvl].mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
        self.embed_sum[lvl].mul_(self.decay).add_(onehot.t() @ x, alpha=1 - self.decay)
        n = self.cluster_size[lvl].sum()
        size = (self.cluster_size[lvl] + 1e-5) / (n + self.codebooks.shape[1] * 1e-5) * n
        self.codebooks[lvl].copy_(self.embed_sum[lvl] / size[:, None])

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """Chunks ``(B, H, A)`` decoded from codes ``(B, L)``."""
        q = sum(self.codebooks[lvl][codes[:, lvl]] for lvl in range(self.n_levels))
        return self.decoder(q).view(-1, self.chunk_size, self.act_dim)

    def vae_loss(self, chunk: torch.Tensor, mask: torch.Tensor,
                 hp: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Masked reconstruction MSE + ``commitment_weight`` × commitment; EMA-updates codebooks."""
        z = self.encoder(chunk.flatten(1))
        q, _, commit = self.quantize(z, update=self.training)
        z_q = z + (q - z).detach()  # straight-through
        recon = self.decoder(z_q).view_as(chunk)
        m = mask[..., None]
        mse = (((recon - chunk) ** 2) * m).sum() / (m.sum() * chunk.shape[-1]).clamp_min(1.0)
        loss = mse + float(hp.get("commitment_weight", 0.25)) * commit
        return loss, {"recon": float(mse.detach()), "commit": float(commit.detach())}

    # -- stage 2 -------------------------------------------------------------------------
    def _heads(self, obs: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if self.obs_model == "gpt" and obs.dim() == 2:
            # one observation: the history an episode starts with (that observation repeated)
            obs = obs[:, None].expand(-1, self.obs_steps, -1)
        h = self.obs_net(obs)
        return h, [head(h) for head in self.code_heads]

    def _offset(self, h: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        onehots = [F.one_hot(codes[:, lvl], self.codebooks.shape[1]).float() for lvl in range(self.n_levels)]
        return self.offset_head(torch.cat([h, *onehots], dim=-1)).view(-1, self.chunk_size, self.act_dim)

    def prior_loss(self, obs: torch.Tensor, chunk: torch.Tensor, mask: torch.Tensor,
                   hp: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Focal losses on the codes + ``offset_loss_weight`` × masked L1 on the offset."""
        with torch.no_grad():
            _, codes, _ = self.quantize(self.encoder(chunk.flatten(1)), update=False)
            residual = chunk - self.decode_codes(codes)
        h, logits = self._heads(obs)
        gamma = float(hp.get("focal_gamma", 2.0))
        weights = [float(hp.get("primary_code_weight", 5.0)), float(hp.get("secondary_code_weight", 0.5))]
        code_loss = sum(weights[min(lvl, 1)] * focal_loss(logits[lvl], codes[:, lvl], gamma)
                        for lvl in range(self.n_levels))
        m = mask[..., None]
        err = (self._offset(h, codes) - residual).abs() * m
        l1 = err.sum() / (m.sum() * chunk.shape[-1]).clamp_min(1.0)
        loss = code_loss + float(hp.get("offset_loss_weight", 1.0)) * l1
        return loss, {"code": float(code_loss.detach()), "offset_l1": float(l1.detach())}

    # -- the trainer's interface ---------------------------------------------------------
    def stages(self, hp: dict[str, Any], n_steps: int) -> list[tuple[str, int, list[dict[str, Any]]]]:
        """``[(name, steps, optimizer param groups)]``: the VQ-VAE, then the observation model."""
        first = max(1, int(round(float(hp.get("vqvae_step_ratio", 0.25)) * n_steps)))
        first = min(first, n_steps - 1) if n_steps > 1 else 1
        vae = [*self.encoder.parameters(), *self.decoder.parameters()]
        prior = [*self.obs_net.parameters(), *self.code_heads.parameters()]
        return [("vqvae", first, [{"params": vae, "lr": float(hp["learning_rate"])}]),
                ("prior", n_steps - first, [
                    {"params": prior, "lr": float(hp["learning_rate"])},
                    {"params": list(self.offset_head.parameters()),
                     "lr": float(hp.get("offset_learning_rate", hp["learning_rate"]))}])]

    def loss(self, obs: torch.Tensor, chunk: torch.Tensor, mask: torch.Tensor, hp: dict[str, Any],
             stage: str = "prior") -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of a training stage."""
        return self.vae_loss(chunk, mask, hp) if stage == "vqvae" else self.prior_loss(obs, chunk, mask, hp)

    @torch.no_grad()
    def predict(self, obs: torch.Tensor,
                generators: Sequence[torch.Generator | None] | None = None) -> torch.Tensor:
        """Chunks ``(B, H, A)``: a code per level, decoded, plus the offset.

        Args:
            obs: ``(B, n_obs_steps, D)`` histories, or ``(B, D)``.
            generators: per row, the generator its codes are sampled with (each level's
                softmax); a None row, or ``generators=None``, takes the most likely codes.
        """
        h, logits = self._heads(obs)
        codes = torch.stack([lg.argmax(dim=-1) for lg in logits], dim=1)
        if generators is not None:
            for j, gen in enumerate(generators):
                if gen is None:
                    continue
                for lvl, lg in enumerate(logits):
                    codes[j, lvl] = torch.multinomial(torch.softmax(lg[j], dim=-1), 1, generator=gen)[0]
        return self.decode_codes(codes) + self._offset(h, codes)
