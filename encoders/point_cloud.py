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
    """

    def __init__(self, in_channels: int = 3, out_dim: int = 64, hidden_dims: tuple[int, ...] = (64, 128, 256)):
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

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """``[..., N, C] -> [..., out_dim]``."""
        return self.forward_points(points)[1]
