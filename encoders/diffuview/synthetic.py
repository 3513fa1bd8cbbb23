"""Analytic multi-view RGB-D scenes for tests and smoke runs (no simulator, exact depth).

Each sample is a textured ground plane ``z = 0`` (colour stripes with random frequencies and phases) with a
coloured sphere on it, seen by V cameras on a ring looking at the origin. Depth is exact ray casting, so warping
between the views is geometrically consistent. Output follows DiffuView's batch format.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from common.camera_geometry import camera_rays, intrinsics_from_fovy, look_at


def synthetic_multiview_batch(
    batch_size: int = 2,
    num_views: int = 4,
    height: int = 32,
    width: int = 32,
    seed: int = 0,
    fovy: float = 60.0,
    max_depth: float = 6.0,
) -> dict[str, torch.Tensor]:
    """``{"rgb" [B,V,3,H,W] in [0,1], "depth" [B,V,H,W], "intrinsics" [B,V,3,3], "extrinsics" [B,V,4,4]}``."""
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    k = torch.from_numpy(intrinsics_from_fovy(fovy, height, width))
    poses = []
    for _ in range(batch_size):
        start = rng.uniform(0, 2 * math.pi)
        row = []
        for v in range(num_views):
            az = start + v * 2 * math.pi / max(num_views, 1) * 0.35 + rng.uniform(-0.1, 0.1)
            radius, elev = rng.uniform(1.4, 1.9), rng.uniform(1.2, 1.8)
            eye = np.array([radius * math.cos(az), radius * math.sin(az), elev])
            row.append(torch.from_numpy(look_at(eye, rng.uniform(-0.1, 0.1, 3) * [1, 1, 0])))
        poses.append(torch.stack(row))
    extrinsics = torch.stack(poses)  # [B, V, 4, 4]
    intrinsics = k.expand(batch_size, num_views, 3, 3).clone()
    rays = torch.einsum("bvij,bvhwj->bvhwi", extrinsics[..., :3, :3], camera_rays(intrinsics, height, width))
    origin = extrinsics[..., None, None, :3, 3].expand_as(rays)
    # ground plane z = 0 (rays have unit camera-z, so the ray parameter is the z-depth)
    s_plane = -origin[..., 2] / rays[..., 2].clamp(max=-1e-6)
    s_plane = torch.where(rays[..., 2] < -1e-6, s_plane, torch.full_like(s_plane, float("inf")))
    # sphere resting on the plane
    centre = torch.cat(
        [0.4 * (torch.rand(batch_size, 2, generator=gen) - 0.5), torch.full((batch_size, 1), 0.3)], 1
    )
    radius = 0.3
    oc = origin - centre[:, None, None, None, :]
    a = (rays * rays).sum(-1)
    bq = 2 * (rays * oc).sum(-1)
    cq = (oc * oc).sum(-1) - radius**2
    disc = bq * bq - 4 * a * cq
    s_sphere = (-bq - disc.clamp_min(0).sqrt()) / (2 * a)
    s_sphere = torch.where((disc > 0) & (s_sphere > 0), s_sphere, torch.full_like(s_sphere, float("inf")))
    hit_sphere = s_sphere < s_plane
    depth = torch.minimum(s_plane, s_sphere)
    valid = depth < max_depth
    depth = torch.where(valid, depth, torch.zeros_like(depth))
    point = origin + depth.unsqueeze(-1) * rays
    freq = 1 + 2 * torch.rand(batch_size, 3, 2, generator=gen)
    phase = 2 * math.pi * torch.rand(batch_size, 3, generator=gen)
    xy = point[..., :2]  # [B, V, H, W, 2]
    arg = torch.einsum("bvhwk,bck->bvhwc", xy, freq) + phase[:, None, None, None, :]
    plane_rgb = 0.5 + 0.4 * torch.sin(arg)
    sphere_rgb = torch.rand(batch_size, 3, generator=gen)[:, None, None, None, :].expand_as(plane_rgb)
    shade = (0.6 + 0.4 * ((point - centre[:, None, None, None, :]) / radius)[..., 2:3]).clamp(0.2, 1.0)
    rgb = torch.where(hit_sphere.unsqueeze(-1), sphere_rgb * shade, plane_rgb)
    rgb = torch.where(valid.unsqueeze(-1), rgb, torch.full_like(rgb, 0.9))  # sky
    return {
        "rgb": rgb.permute(0, 1, 4, 2, 3).contiguous().clamp(0, 1),
        "depth": depth.contiguous(),
        "intrinsics": intrinsics,
        "extrinsics": extrinsics,
    }
