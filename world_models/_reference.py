"""Brute-force dense Gaussian compositing: the ground truth the packed renderer is tested and benchmarked against.

It shares ``project_gaussians`` with the packed renderer and then evaluates *every* (pixel, Gaussian) pair of a
camera as a dense ``[H*W, G]`` tensor, composited with ``cumprod``. Same rules: pixel box from the projected
radius, alpha threshold, alpha clamp, early stop at transmittance 1e-4. Memory grows as ``H*W*G``: small scenes only.
"""

from __future__ import annotations

import torch

from common.camera_geometry import pixel_grid
from world_models.gaussian_renderer import (
    ALPHA_THRESHOLD,
    EPS2D,
    TRANSMITTANCE_MIN,
    _background,
    _camera_batch,
    project_gaussians,
)
from world_models.gaussians import Gaussians


def render_gaussians_dense(
    gaussians: Gaussians,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    height: int,
    width: int,
    background=None,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = EPS2D,
    alpha_max: float = 0.99,
    alpha_threshold: float = ALPHA_THRESHOLD,
) -> dict[str, torch.Tensor]:
    """Same interface and outputs as ``render_gaussians`` (torch backend), computed densely."""
    intrinsics, extrinsics, has_views = _camera_batch(intrinsics, extrinsics, gaussians.batch_size)
    proj = project_gaussians(gaussians, intrinsics, extrinsics, height, width, near_plane, far_plane, eps2d,
                             alpha_threshold)
    b, v, g = proj["depth"].shape
    dtype = gaussians.means.dtype
    pix = pixel_grid(height, width, device=gaussians.device, dtype=dtype)[..., :2].reshape(-1, 1, 2)  # [HW, 1, 2]
    rgbs, depths, alphas = [], [], []
    for bi in range(b):
        for vi in range(v):
            order = torch.argsort(proj["depth"][bi, vi].detach(), stable=True)
            mean2d = proj["mean2d"][bi, vi][order]
            conic = proj["conic"][bi, vi][order]
            radius = proj["radius"][bi, vi][order].to(dtype)
            visible = proj["visible"][bi, vi][order]
            opacity = gaussians.opacities[bi][order]
            color = gaussians.colors[bi][order]
            z = proj["depth"][bi, vi][order]
            d = pix - mean2d.unsqueeze(0)  # [HW, G, 2]
            dx, dy = d[..., 0], d[..., 1]
            sigma = 0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) + conic[:, 1] * dx * dy
            raw = opacity * torch.exp(-sigma)
            inside = (dx.abs() <= radius[:, 0]) & (dy.abs() <= radius[:, 1]) & visible
            use = inside & (sigma >= 0) & (raw.detach() >= alpha_threshold)
            alpha = torch.where(use, raw.clamp(max=alpha_max), torch.zeros_like(raw))
            keep_incl = torch.cumprod(1.0 - alpha, dim=1)
            trans = torch.cat((torch.ones_like(keep_incl[:, :1]), keep_incl[:, :-1]), dim=1)
            alive = (keep_incl.detach() > TRANSMITTANCE_MIN).to(dtype)
            w = trans * alpha * alive  # [HW, G]
            rgbs.append((w @ color).reshape(height, width, 3))
            depths.append((w @ z).reshape(height, width))
            alphas.append(w.sum(-1).reshape(height, width))
    rgb = torch.stack(rgbs).reshape(b, v, height, width, 3)
    depth_acc = torch.stack(depths).reshape(b, v, height, width)
    alpha = torch.stack(alphas).reshape(b, v, height, width)
    bg = _background(background, b, v, rgb)
    rgb = rgb + (1.0 - alpha).unsqueeze(-1) * bg[:, :, None, None, :]
    out = {"rgb": rgb, "depth": depth_acc / alpha.clamp_min(1e-10), "depth_accumulated": depth_acc, "alpha": alpha}
    if not has_views:
        out = {key: value.squeeze(1) for key, value in out.items()}
    return out
