"""Dense voxel grid of a point cloud: occupancy + mean colour.

Axis order (fixed; ``grid_sample`` users depend on it): the grid tensor is ``[C, D, H, W]`` with
**D = z, H = y, W = x**, i.e. ``grid[c, k, j, i]`` is the voxel with x index ``i``, y index ``j``, z index ``k``.
This is exactly the layout ``torch.nn.functional.grid_sample`` expects for 5-D inputs whose sampling grid's last
dim is ``(x, y, z)`` normalised to [-1, 1] over the box with ``align_corners=False`` (voxel centres at
``box_min + (index + 0.5) * voxel_size``). Channels: 0 = occupancy (1 if any point falls in the voxel),
1..3 = mean rgb of those points (0 where empty; only if colours are given).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def voxelize(
    points: torch.Tensor,
    colors: torch.Tensor | None,
    box: tuple[Sequence[float], Sequence[float]],
    resolution: int | Sequence[int],
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Voxelise ``points`` ``[..., P, 3]`` (with ``colors`` ``[..., P, 3]`` or None) inside ``box = (min, max)``.

    Args:
        resolution: voxels per axis, one int or ``(nx, ny, nz)``.
        mask: optional ``[..., P]`` bool of points to use; points outside the box are always dropped.
    Returns:
        ``[..., C, nz, ny, nx]`` float grid with ``C = 4`` (occupancy + rgb) or ``C = 1`` without colours.
    """
    res = [int(resolution)] * 3 if isinstance(resolution, int) else [int(r) for r in resolution]
    if len(res) != 3 or min(res) <= 0:
        raise ValueError(f"resolution must be a positive int or (nx, ny, nz), got {resolution}")
    lo = torch.as_tensor(box[0], dtype=points.dtype, device=points.device)
    hi = torch.as_tensor(box[1], dtype=points.dtype, device=points.device)
    if lo.shape != (3,) or hi.shape != (3,) or bool((lo >= hi).any()):
        raise ValueError(f"box must be (xyz_min, xyz_max) with min < max, got {box}")
    batch = points.shape[:-2]
    p = points.shape[-2]
    xyz = points.reshape(-1, p, 3)
    nb = xyz.shape[0]
    sizes = torch.tensor(res, device=points.device)
    cell = ((xyz - lo) / (hi - lo) * sizes).floor().long()  # [B, P, 3] (ix, iy, iz)
    keep = ((cell >= 0) & (cell < sizes)).all(-1)
    if mask is not None:
        keep &= mask.reshape(-1, p).to(torch.bool)
    nx, ny, nz = res
    flat_idx = (cell[..., 2] * ny + cell[..., 1]) * nx + cell[..., 0]  # z-major: matches [D=z, H=y, W=x]
    flat_idx = flat_idx + torch.arange(nb, device=points.device).unsqueeze(1) * (nx * ny * nz)
    flat_idx = flat_idx[keep]
    total = nb * nx * ny * nz
    count = torch.zeros(total, dtype=points.dtype, device=points.device)
    count.index_add_(0, flat_idx, torch.ones_like(flat_idx, dtype=points.dtype))
    channels = [(count > 0).to(points.dtype)]
    if colors is not None:
        col = colors.reshape(-1, p, 3).to(points.dtype)[keep]
        summed = torch.zeros(total, 3, dtype=points.dtype, device=points.device)
        summed.index_add_(0, flat_idx, col)
        mean = summed / count.clamp_min(1).unsqueeze(-1)
        channels += [mean[:, 0], mean[:, 1], mean[:, 2]]
    grid = torch.stack(channels, dim=1).reshape(nb, nz, ny, nx, len(channels)).permute(0, 4, 1, 2, 3)
    return grid.reshape(*batch, len(channels), nz, ny, nx).contiguous()
