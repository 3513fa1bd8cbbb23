"""FiLM-conditioned Q-Former: compress multi-scale UNet features into K observation tokens (DiffuView stage 2).

Each feature scale ``[B, C_i, h_i, w_i]`` is projected to width D, gets a learned per-scale embedding and fixed 2D
sin-cos positions (in normalised image coordinates, so all scales share one frame), and the scales are flattened
into one memory sequence. K learnable queries pass through ``num_layers`` blocks of
``self-attention -> FiLM(text) -> cross-attention to the memory -> MLP`` (pre-LayerNorm, residual). FiLM scales and
shifts the query stream per layer from the instruction's text embedding: ``q <- q * (1 + gamma) + beta``.
``use_film=False`` (ablation) removes the modulation, so the tokens no longer depend on the instruction.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def sincos_2d(height: int, width: int, dim: int, device=None) -> torch.Tensor:
    """Fixed 2D sin-cos positions ``[h*w, dim]`` at normalised pixel centres (``(j + .5) / w``, ``(i + .5) / h``)."""
    if dim % 4:
        raise ValueError(f"dim must be divisible by 4 for 2D sin-cos positions, got {dim}")
    ys = (torch.arange(height, device=device, dtype=torch.float32) + 0.5) / height
    xs = (torch.arange(width, device=device, dtype=torch.float32) + 0.5) / width
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    freqs = torch.exp(
        torch.arange(dim // 4, device=device, dtype=torch.float32) * (-math.log(100.0) / (dim // 4))
    )
    freqs = freqs * 2 * math.pi * 8  # from 8 cycles per image width down to ~0.08
    out = [
        torch.sin(xx[..., None] * freqs),
        torch.cos(xx[..., None] * freqs),
        torch.sin(yy[..., None] * freqs),
        torch.cos(yy[..., None] * freqs),
    ]
    return torch.cat(out, dim=-1).flatten(0, 1)


class _QFormerLayer(nn.Module):
    def __init__(self, dim: int, heads: int, text_dim: int, use_film: bool, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm_sa, self.norm_ca, self.norm_mem, self.norm_mlp = (nn.LayerNorm(dim) for _ in range(4))
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.film = nn.Linear(text_dim, 2 * dim) if use_film else None

    def forward(self, q: torch.Tensor, memory: torch.Tensor, text: torch.Tensor | None) -> torch.Tensor:
        h = self.norm_sa(q)
        q = q + self.self_attn(h, h, h, need_weights=False)[0]
        if self.film is not None:
            gamma, beta = self.film(text).unsqueeze(1).chunk(2, dim=-1)
            q = q * (1.0 + gamma) + beta
        mem = self.norm_mem(memory)
        q = q + self.cross_attn(self.norm_ca(q), mem, mem, need_weights=False)[0]
        return q + self.mlp(self.norm_mlp(q))


class FiLMQFormer(nn.Module):
    """``forward(features: list of [B, C_i, h_i, w_i], text_emb [B, text_dim]) -> [B, num_queries, dim]``.

    Args:
        feature_channels: ``C_i`` of each scale (e.g. ``DiffuViewUNetEncoder.feature_channels``).
        num_queries: K observation tokens; dim: D; num_layers / num_heads: Q-Former depth / heads.
        text_dim: instruction embedding width (384 for MiniLM, 512 for CLIP ViT-B text).
        use_film: FiLM modulation by the instruction (ablation flag).
    """

    def __init__(
        self,
        feature_channels: list[int],
        num_queries: int = 16,
        dim: int = 128,
        num_layers: int = 2,
        num_heads: int = 4,
        text_dim: int = 384,
        use_film: bool = True,
    ):
        super().__init__()
        if not feature_channels:
            raise ValueError("feature_channels must list at least one scale")
        self.dim, self.num_queries, self.text_dim, self.use_film = dim, num_queries, text_dim, use_film
        self.proj = nn.ModuleList(nn.Conv2d(c, dim, 1) for c in feature_channels)
        self.scale_embed = nn.Parameter(torch.randn(len(feature_channels), dim) * 0.02)
        self.queries = nn.Parameter(torch.randn(num_queries, dim) * 0.02)
        self.layers = nn.ModuleList(
            _QFormerLayer(dim, num_heads, text_dim, use_film) for _ in range(num_layers)
        )
        self.norm_out = nn.LayerNorm(dim)

    def memory(self, features: list[torch.Tensor]) -> torch.Tensor:
        """Flattened multi-scale tokens ``[B, sum_i h_i * w_i, D]``."""
        if len(features) != len(self.proj):
            raise ValueError(f"expected {len(self.proj)} feature scales, got {len(features)}")
        tokens = []
        for i, (proj, feat) in enumerate(zip(self.proj, features)):
            h, w = feat.shape[-2:]
            x = proj(feat).flatten(2).transpose(1, 2)
            tokens.append(x + self.scale_embed[i] + sincos_2d(h, w, self.dim, feat.device).to(x.dtype))
        return torch.cat(tokens, dim=1)

    def forward(self, features: list[torch.Tensor], text_emb: torch.Tensor | None = None) -> torch.Tensor:
        if self.use_film:
            if text_emb is None:
                raise ValueError("use_film=True needs text_emb [B, text_dim]")
            if text_emb.shape[-1] != self.text_dim:
                raise ValueError(f"text_emb must be [B, {self.text_dim}], got {tuple(text_emb.shape)}")
        memory = self.memory(features)
        q = self.queries.unsqueeze(0).expand(memory.shape[0], -1, -1)
        text = text_emb.to(memory.dtype) if (self.use_film and text_emb is not None) else None
        for layer in self.layers:
            q = layer(q, memory, text)
        return self.norm_out(q)
