"""ACT (Zhao et al. 2023, "Action Chunking with Transformers"), for state observations.

A conditional VAE over action chunks, following the paper and LeRobot's layout:

- **training encoder** (the CVAE's posterior): a transformer encoder over the tokens
  ``[CLS, state, a_1 … a_H]`` (learned projections, sinusoidal positions, padded actions masked
  out of attention) whose CLS output gives the latent's mean and log-variance;
- **policy**: a transformer encoder over ``[latent, state]`` and a transformer decoder whose
  ``H`` learned queries cross-attend to it, one per chunk step, → the action chunk ``(B, H, A)``.

Loss: L1 between predicted and true (z-scored) actions over unmasked steps, plus ``kl_weight``
× KL(posterior ‖ N(0, I)). At inference the latent is 0 (the prior's mean).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

__all__ = ["ACTModel"]


def sinusoidal(n: int, dim: int) -> torch.Tensor:
    """Fixed sinusoidal position table ``(n, dim)``."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(n, dim)
    table[:, 0::2] = torch.sin(pos * div)
    table[:, 1::2] = torch.cos(pos * div[: dim // 2])
    return table


def _encoder(d: int, heads: int, ff: int, layers: int, dropout: float) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(d, heads, ff, dropout, batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ACTModel(nn.Module):
    """The CVAE; shapes: ``obs (B, obs_dim)``, ``chunk (B, H, act_dim)``, ``mask (B, H)``.

    Args:
        obs_dim: observation size.
        act_dim: action size.
        chunk_size: ``H``.
        dim_model, n_heads, dim_feedforward, n_encoder_layers, n_decoder_layers,
        n_vae_encoder_layers, latent_dim, dropout: transformer sizes (presets in
            ``manifests/study/act.json``; the study's: 256 wide, 8 heads, FFN 2048, 4 + 1
            layers, a 4-layer VAE encoder, latent 32, dropout 0.1).
    """

    def __init__(self, obs_dim: int, act_dim: int, chunk_size: int, *, dim_model: int,
                 n_heads: int, dim_feedforward: int, n_encoder_layers: int, n_decoder_layers: int,
                 n_vae_encoder_layers: int, latent_dim: int, dropout: float):
        super().__init__()
        d = dim_model
        self.chunk_size, self.latent_dim = chunk_size, latent_dim
        # CVAE posterior q(z | state, chunk)
        self.vae_cls = nn.Parameter(torch.zeros(1, 1, d))
        self.vae_state = nn.Linear(obs_dim, d)
        self.vae_action = nn.Linear(act_dim, d)
        self.vae_encoder = _encoder(d, n_heads, dim_feedforward, n_vae_encoder_layers, dropout)
        self.vae_out = nn.Linear(d, 2 * latent_dim)
        self.register_buffer("vae_pos", sinusoidal(chunk_size + 2, d)[None], persistent=False)
        # policy p(chunk | state, z)
        self.latent_in = nn.Linear(latent_dim, d)
        self.state_in = nn.Linear(obs_dim, d)
        self.enc_pos = nn.Parameter(torch.zeros(1, 2, d))
        self.encoder = _encoder(d, n_heads, dim_feedforward, n_encoder_layers, dropout)
        layer = nn.TransformerDecoderLayer(d, n_heads, dim_feedforward, dropout, batch_first=True)
        self.decoder = nn.TransformerDecoder(layer, n_decoder_layers)
        self.queries = nn.Parameter(torch.zeros(1, chunk_size, d))
        self.head = nn.Linear(d, act_dim)
        nn.init.normal_(self.queries, std=0.02)
        nn.init.normal_(self.enc_pos, std=0.02)

    def posterior(self, obs: torch.Tensor, chunk: torch.Tensor,
                  mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance ``(B, latent_dim)`` of q(z | obs, chunk)."""
        b = obs.shape[0]
        tokens = torch.cat([self.vae_cls.expand(b, -1, -1), self.vae_state(obs)[:, None],
                            self.vae_action(chunk)], dim=1) + self.vae_pos
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=obs.device), mask <= 0], dim=1)
        out = self.vae_encoder(tokens, src_key_padding_mask=pad)[:, 0]
        mu, logvar = self.vae_out(out).chunk(2, dim=-1)
        return mu, logvar

    def decode(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The action chunk ``(B, H, act_dim)`` for observations and latents."""
        b = obs.shape[0]
        memory = self.encoder(torch.stack([self.latent_in(z), self.state_in(obs)], dim=1) + self.enc_pos)
        out = self.decoder(self.queries.expand(b, -1, -1), memory)
        return self.head(out)

    def loss(self, obs: torch.Tensor, chunk: torch.Tensor, mask: torch.Tensor,
             hp: dict[str, Any], stage: str = "train") -> tuple[torch.Tensor, dict[str, float]]:
        """Masked L1 + ``kl_weight`` × KL; returns ``(loss, {"l1", "kl"})``."""
        mu, logvar = self.posterior(obs, chunk, mask)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        pred = self.decode(obs, z)
        m = mask[..., None]
        l1 = ((pred - chunk).abs() * m).sum() / (m.sum() * chunk.shape[-1]).clamp_min(1.0)
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
        loss = l1 + float(hp.get("kl_weight", 10.0)) * kl
        return loss, {"l1": float(l1.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def predict(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Chunks ``(B, H, act_dim)`` with the latent at the prior mean (0)."""
        z = torch.zeros(obs.shape[0], self.latent_dim, device=obs.device)
        return self.decode(obs, z)
