"""DP4's 3D global encoder: voxelise the cropped point cloud, a small 3D UNet, trilinear feature sampling.

Axis order (the one thing to get right): grids and feature volumes are ``[B, C, D, H, W]`` with
**D = z, H = y, W = x** (``common.voxel.voxelize``'s layout). ``F.grid_sample`` on a 5-D input reads the
last dim of its sampling grid as ``(x, y, z)`` indexing ``(W, H, D)``, so world points normalised per axis to
``[-1, 1]`` over the workspace box are passed **in xyz order, unpermuted**. With ``align_corners=False`` the
normalised coordinate ``2 (p - box_min) / (box_max - box_min) - 1`` lands voxel ``i``'s centre
(``box_min + (i + .5) * voxel_size``) exactly, so sampling at a voxel centre returns that voxel's features.
Points outside the box are clamped to the border voxels (``padding_mode="border"``).

Input channels: occupancy, mean rgb (if the cloud has colours) and three normalised voxel-centre coordinates
(CoordConv: lets the small CNN know where it is). Resolution is a constructor argument (paper 100^3; the CPU
preset uses 16-24^3: a 100^3 grid costs ~4 s fwd+bwd at batch 8 on this CPU).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from common.voxel import voxelize


def _group_norm(channels: int) -> nn.GroupNorm:
    groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
    return nn.GroupNorm(groups, channels)


def _conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=stride, padding=1, bias=False), _group_norm(cout),
                         nn.ReLU(inplace=True))


def normalize_points(xyz: torch.Tensor, box_min: torch.Tensor, box_max: torch.Tensor) -> torch.Tensor:
    """World points ``[..., 3]`` -> ``grid_sample`` coordinates in ``[-1, 1]`` (xyz order, align_corners=False)."""
    return 2.0 * (xyz - box_min) / (box_max - box_min) - 1.0


def sample_volume(volume: torch.Tensor, xyz: torch.Tensor, box_min: torch.Tensor, box_max: torch.Tensor) -> torch.Tensor:
    """Trilinearly sample ``volume [B, C, D=z, H=y, W=x]`` at world points ``xyz [B, N, 3]`` -> ``[B, N, C]``."""
    if volume.dim() != 5 or xyz.dim() != 3 or xyz.shape[0] != volume.shape[0] or xyz.shape[-1] != 3:
        raise ValueError(f"need volume [B, C, D, H, W] and points [B, N, 3], got {tuple(volume.shape)} and "
                         f"{tuple(xyz.shape)}")
    grid = normalize_points(xyz.to(volume.dtype), box_min.to(volume), box_max.to(volume))
    sampled = F.grid_sample(volume, grid[:, :, None, None, :], mode="bilinear", padding_mode="border",
                            align_corners=False)  # [B, C, N, 1, 1]
    return sampled[..., 0, 0].transpose(1, 2)


class VoxelEncoder(nn.Module):
    """Point cloud ``[..., N, 3 or 6]`` -> feature volume ``[B', C, D, H, W]`` and pooled feature ``[..., out_dim]``.

    Architecture (UNet-lite): stem conv (``width``) -> stride-2 conv (``2 width``) -> conv -> trilinear upsample
    -> concat with the stem -> conv to ``feature_dim``. Every conv is Conv3d + GroupNorm + ReLU. The pooled
    feature is ``Linear(max || mean over the bottleneck)`` + LayerNorm, for the policy's conditioning.

    Args:
        box_min, box_max: the workspace box (the task's point-cloud crop), world frame, metres.
        resolution: voxels per axis (int or ``(nx, ny, nz)``).
        use_rgb: use colour channels 3:6 of the cloud (a ``[N, 3]`` cloud then raises).
        width: stem channels; feature_dim: channels of the output volume; out_dim: pooled feature size.
    """

    def __init__(
        self,
        box_min: Sequence[float],
        box_max: Sequence[float],
        resolution: int | Sequence[int] = 20,
        use_rgb: bool = True,
        width: int = 16,
        feature_dim: int = 32,
        out_dim: int = 64,
    ):
        super().__init__()
        box_min = torch.as_tensor(box_min, dtype=torch.float32)
        box_max = torch.as_tensor(box_max, dtype=torch.float32)
        if box_min.shape != (3,) or box_max.shape != (3,) or bool((box_min >= box_max).any()):
            raise ValueError(f"box must be two xyz triples with min < max, got {box_min.tolist()}, {box_max.tolist()}")
        self.register_buffer("box_min", box_min)
        self.register_buffer("box_max", box_max)
        self.resolution = (int(resolution),) * 3 if isinstance(resolution, int) else tuple(int(r) for r in resolution)
        if len(self.resolution) != 3 or min(self.resolution) < 2:
            raise ValueError(f"resolution must be an int or (nx, ny, nz), each >= 2, got {resolution}")
        self.use_rgb = use_rgb
        in_channels = (4 if use_rgb else 1) + 3
        self.stem = nn.Sequential(_conv_block(in_channels, width), _conv_block(width, width))
        self.down = nn.Sequential(_conv_block(width, 2 * width, stride=2), _conv_block(2 * width, 2 * width))
        self.up = nn.Sequential(_conv_block(3 * width, feature_dim), nn.Conv3d(feature_dim, feature_dim, 3, padding=1))
        self.pool_head = nn.Sequential(nn.Linear(4 * width, out_dim), nn.LayerNorm(out_dim))
        self.feature_dim, self.out_dim = feature_dim, out_dim

    def voxelize(self, points: torch.Tensor) -> torch.Tensor:
        """``[B, N, 3 or 6]`` -> input grid ``[B, C_in, D=z, H=y, W=x]`` (occupancy, rgb, voxel-centre coords)."""
        if points.dim() != 3 or points.shape[-1] < (6 if self.use_rgb else 3):
            raise ValueError(f"points must be [B, N, {6 if self.use_rgb else 3}+] (xyz[rgb]), got {tuple(points.shape)}")
        colors = points[..., 3:6] if self.use_rgb else None
        grid = voxelize(points[..., :3], colors, (self.box_min, self.box_max), self.resolution)
        nx, ny, nz = self.resolution
        axes = [torch.linspace(-1 + 1 / n, 1 - 1 / n, n, device=points.device, dtype=grid.dtype) for n in (nz, ny, nx)]
        zz, yy, xx = torch.meshgrid(*axes, indexing="ij")
        coords = torch.stack((xx, yy, zz)).expand(grid.shape[0], 3, nz, ny, nx)
        return torch.cat((grid, coords), dim=1)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``points [..., N, 3|6]`` -> ``(volume [prod(...), feature_dim, D, H, W], pooled [..., out_dim])``."""
        batch = points.shape[:-2]
        flat = points.reshape(-1, *points.shape[-2:]).float()
        x0 = self.stem(self.voxelize(flat))
        x1 = self.down(x0)
        up = F.interpolate(x1, size=x0.shape[2:], mode="trilinear", align_corners=False)
        volume = self.up(torch.cat((x0, up), dim=1))
        pooled = torch.cat((x1.amax(dim=(2, 3, 4)), x1.mean(dim=(2, 3, 4))), dim=1)
        return volume, self.pool_head(pooled).reshape(*batch, self.out_dim)

    def sample(self, volume: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
        """Features at world points: ``volume [B, C, D, H, W]``, ``xyz [B, N, 3]`` -> ``[B, N, C]``."""
        return sample_volume(volume, xyz, self.box_min, self.box_max)
