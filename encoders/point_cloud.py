"""DP3 point-cloud encoder: a shared per-point MLP, max-pool over points, a LayerNorm'd projection.

``[..., N, C] -> [..., out_dim]`` with C = 3 (xyz) or 6 (xyz + rgb). Per-point features ``[..., N, 256]`` (before
pooling) are available from :meth:`PointCloudEncoder.forward_points` for models that need them (DP4's Gaussian
regressor).
"""

from __future__ import annotations

import torch
from torch import nn


class PointCloudEncoder(nn.Module):
    """DP3's "DP3Encoder": Linear-LayerNorm-ReLU x3 (widths ``hidden_dims``), max over points, Linear+LayerNorm.

    Args:
        in_channels: 3 (xyz) or 6 (xyz + rgb); extra channels of the input beyond these are ignored, so an xyzrgb
            cloud can feed an xyz encoder.
        out_dim: pooled feature size (64 in DP3).
        hidden_dims: per-point MLP widths (64, 128, 256 in DP3).
        sparse_backward: in training, find each cloud's max-pool winners without autograd, then rerun the MLP with
            autograd only on those points (about 100 of 512). The pooled output and every gradient are the same
            (the max-pool sends gradient to its winners only and the MLP is per point), at a fraction of the
            cost of back-propagating through all points.
    """

    def __init__(self, in_channels: int = 3, out_dim: int = 64, hidden_dims: tuple[int, ...] = (64, 128, 256),
                 sparse_backward: bool = True):
        super().__init__()
        if in_channels < 1:
            raise ValueError(f"in_channels must be >= 1, got {in_channels}")
        layers: list[nn.Module] = []
        width = in_channels
        for h in hidden_dims:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.ReLU()]
            width = h
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))
        self.in_channels = in_channels
        self.out_dim = out_dim
        self.point_dim = width
        self.sparse_backward = sparse_backward

    def _check(self, points: torch.Tensor) -> torch.Tensor:
        if points.ndim < 2 or points.shape[-1] < self.in_channels:
            raise ValueError(
                f"point cloud must be [..., N, >={self.in_channels}] (xyz first), got {tuple(points.shape)}"
            )
        return points[..., : self.in_channels].float()

    def forward_points(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[..., N, C] -> (per-point features [..., N, point_dim], pooled [..., out_dim])``."""
        per_point = self.point_mlp(self._check(points))
        pooled = self.projection(per_point.max(dim=-2).values)
        return per_point, pooled

    _SEARCH_CHUNK_POINTS = 2048
    """points per chunk of the no-grad winner search on CPU: the widest activation ([2048, 256] fp32, 2 MiB) stays
    in cache instead of one [M * N, 256] tensor (134 MB at batch 128) streamed through memory once per op."""

    @torch.no_grad()
    def _winners(self, flat: torch.Tensor) -> torch.Tensor:
        """``[M, N, C] -> [M, point_dim]``: index of the point holding each channel's max (the first on ties).

        The same modules as ``point_mlp(flat).argmax(dim=-2)`` row for row (so the same indices), run over a few
        clouds at a time on CPU with in-place ReLUs; one pass on CUDA, where larger kernels are faster."""
        m, n = flat.shape[:2]
        chunk = max(1, self._SEARCH_CHUNK_POINTS // n) if flat.device.type == "cpu" else m
        out = torch.empty(m, self.point_dim, dtype=torch.long, device=flat.device)
        for start in range(0, m, chunk):
            h = flat[start:start + chunk]
            for layer in self.point_mlp:
                h = h.relu_() if isinstance(layer, nn.ReLU) else layer(h)  # relu_ only ever sees a fresh output
            out[start:start + chunk] = h.max(dim=-2).indices
        return out

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``[..., N, C] -> [..., out_dim]``."""
        needs_grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())
        if not (self.sparse_backward and needs_grad):
            return self.forward_points(points)[1]
        x = self._check(points)
        lead, n = x.shape[:-2], x.shape[-2]
        flat = x.reshape(-1, n, x.shape[-1])  # [M, N, C]
        with torch.no_grad():
            winners = self._winners(flat)  # [M, point_dim]: the point holding each channel's max
            is_winner = torch.zeros(flat.shape[:2], dtype=torch.int8, device=x.device).scatter_(1, winners, 1)
            k = int(is_winner.sum(1).max())
            # winners first; the rest of the first k are ordinary points, which cannot change a max over all points
            subset = torch.argsort(is_winner, dim=1, descending=True, stable=True)[:, :k]
        picked = flat.gather(1, subset.unsqueeze(-1).expand(-1, -1, flat.shape[-1]))  # [M, k, C]
        pooled = self.projection(self.point_mlp(picked).max(dim=-2).values)
        return pooled.reshape(*lead, self.out_dim)
