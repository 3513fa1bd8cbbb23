"""One fused depth -> cropped, FPS-sampled point cloud step, used by ``make_env`` inside the base env's step.

Why: the composable ``Transform`` chain (``DepthToPointCloud`` -> ``CropPointCloud`` -> ``FarthestPointSample``)
back-projects every pixel of every view and carries a dense ``[V*H*W, C]`` cloud plus mask through three
transforms; per env step that costs more than the FPS itself. ``FusedPointCloud`` computes **the same values**
(bit-identical, tested in ``tests/test_point_cloud_transforms.py`` and ``tests/test_envs_specs.py``) with less
work:

* the per-pixel camera rays ``K^-1 [u, v, 1]`` are computed once per intrinsics (with the same
  ``camera_rays`` call, so the same numbers) and cached;
* only pixels with depth > 0 are back-projected, with the same elementwise product as the dense path and a rigid
  transform whose float32 results equal ``transform_points``'s (so each point has exactly the same coordinates);
* the crop and the colours are applied to the valid points only, and FPS runs on the compacted cloud, whose order
  (view, row, column) is the order of the dense cloud's valid points, so FPS picks the same points.

Keep the ``Transform``s for tensordicts from other sources (replay buffers, other envs).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from common.camera_geometry import camera_rays
from envs.transforms.fps import BACKENDS, farthest_point_sample, fps_indices_fpsample


def rigid_transform(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``R @ p + t`` for points ``[P, 3]`` and one pose ``[4, 4]``, as plain multiply-adds in a fixed order.

    Gives the same float32 numbers as ``camera_geometry.transform_points`` (a 3x3 ``bmm`` per point, no fused
    multiply-add on CPU; tested) at a fraction of its cost for a few thousand points.
    """
    rot, trans = pose[:3, :3], pose[:3, 3]
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return torch.stack([rot[i, 0] * x + rot[i, 1] * y + rot[i, 2] * z + trans[i] for i in range(3)], dim=-1)


class FusedPointCloud:
    """Depth (+ rgb) of V views -> world-frame cloud cropped to a box and FPS-sampled to ``num_points``.

    Args:
        num_points: N.
        box_min, box_max: workspace box corners (world frame, metres).
        rgb: append ``pixels / 255`` (-> ``[N, 6]``), else ``[N, 3]``.
        backend, bucket_height: FPS backend (see ``farthest_point_sample``).

    Call with ``depth`` ``[H, W]`` / ``[V, H, W]`` float32, ``intrinsics`` ``[(V,) 3, 3]``, ``extrinsics``
    ``[(V,) 4, 4]``, ``pixels`` ``[(V,) H, W, 3]`` uint8 (needed if ``rgb``); returns ``[N, C]`` float32 on the
    inputs' device. Padding rules (fewer valid points than N, none at all) are those of ``farthest_point_sample``.
    """

    def __init__(
        self,
        num_points: int,
        box_min: Sequence[float],
        box_max: Sequence[float],
        rgb: bool = True,
        backend: str = "auto",
        bucket_height: int = 5,
    ) -> None:
        if int(num_points) <= 0:
            raise ValueError(f"num_points must be positive, got {num_points}")
        if backend not in BACKENDS:
            raise ValueError(f"unknown FPS backend {backend!r}; valid: {BACKENDS}")
        lo = torch.as_tensor(np.asarray(box_min, dtype=np.float32)).flatten()
        hi = torch.as_tensor(np.asarray(box_max, dtype=np.float32)).flatten()
        if lo.shape != (3,) or hi.shape != (3,) or bool((lo >= hi).any()):
            raise ValueError(f"crop box must be two xyz corners with min < max, got {box_min} and {box_max}")
        self.num_points, self.rgb, self.backend, self.bucket_height = int(num_points), bool(rgb), backend, int(bucket_height)
        self.box_min, self.box_max = lo, hi
        self.channels = 6 if self.rgb else 3
        self._rays: dict[tuple, torch.Tensor] = {}

    def rays(self, intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """Cached ``camera_rays(intrinsics, H, W)``: ``[(V,) H, W, 3]`` (recomputed only for new intrinsics)."""
        k = intrinsics.detach()
        key = (k.device, k.dtype, height, width, k.cpu().numpy().tobytes())
        rays = self._rays.get(key)
        if rays is None:
            if len(self._rays) >= 16:  # camera fovy or image size changed repeatedly: keep the cache small
                self._rays.clear()
            rays = self._rays[key] = camera_rays(k, height, width)
        return rays

    def __call__(
        self,
        depth: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        pixels: torch.Tensor | None = None,
    ) -> torch.Tensor:
        if self.rgb and pixels is None:
            raise ValueError("FusedPointCloud(rgb=True) needs pixels")
        height, width = depth.shape[-2:]
        intrinsics = intrinsics.to(depth.dtype)
        extrinsics = extrinsics.to(depth.dtype)
        rays = self.rays(intrinsics, height, width)
        if depth.dim() == 2:  # one view: same shapes as the dense path, no view dim
            views = [(depth, rays, extrinsics, pixels)]
        else:
            views = [(depth[v], rays[v], extrinsics[v], None if pixels is None else pixels[v]) for v in range(depth.shape[0])]
        if depth.device.type == "cpu":
            pieces = [self._view_numpy(*view) for view in views]
        else:
            pieces = [self._view_torch(*view) for view in views]
        points = pieces[0] if len(pieces) == 1 else torch.cat(pieces, dim=0)
        return self.sample(points)

    def _view_torch(self, d, rays, pose, pix) -> torch.Tensor:
        """One view on any device: cropped points ``[P, C]`` in pixel order."""
        lo, hi = self.box_min.to(d.device), self.box_max.to(d.device)
        flat = d.reshape(-1)
        idx = torch.nonzero(flat > 0).squeeze(1)  # valid pixels, row-major (the dense cloud's order)
        cam = rays.reshape(-1, 3).index_select(0, idx) * flat.index_select(0, idx).unsqueeze(-1)  # rays * depth
        xyz = rigid_transform(cam, pose)
        inside = ((xyz >= lo) & (xyz <= hi)).all(-1)
        keep = idx[inside]
        xyz = xyz[inside]
        if self.rgb:
            col = pix.reshape(-1, 3).index_select(0, keep).to(d.dtype).div(255.0)
            xyz = torch.cat([xyz, col], dim=-1)
        return xyz

    def _view_numpy(self, d, rays, pose, pix) -> torch.Tensor:
        """One CPU view with numpy (a few us per op instead of torch's dispatch cost); same float32 operations as
        ``_view_torch`` in the same order, so the same numbers."""
        flat = d.numpy().reshape(-1)
        idx = np.flatnonzero(flat > 0)
        dv = flat[idx]
        ray = rays.numpy().reshape(-1, 3)[idx]
        x, y, z = ray[:, 0] * dv, ray[:, 1] * dv, ray[:, 2] * dv
        rot, trans = pose.numpy()[:3, :3], pose.numpy()[:3, 3]
        lo, hi = self.box_min.numpy(), self.box_max.numpy()
        world = []
        inside = np.ones(idx.shape, dtype=bool)
        for i in range(3):
            w = rot[i, 0] * x + rot[i, 1] * y + rot[i, 2] * z + trans[i]
            inside &= (w >= lo[i]) & (w <= hi[i])
            world.append(w)
        out = np.empty((int(inside.sum()), self.channels), dtype=np.float32)
        for i in range(3):
            out[:, i] = world[i][inside]
        if self.rgb:
            out[:, 3:] = pix.numpy().reshape(-1, 3)[idx[inside]].astype(np.float32) / np.float32(255.0)
        return torch.from_numpy(out)

    def sample(self, points: torch.Tensor) -> torch.Tensor:
        """FPS of a compacted cloud ``[P, C]`` (every point valid) to ``[N, C]``."""
        num, count = self.num_points, points.shape[0]
        if count == 0:
            return points.new_zeros(num, points.shape[1])
        backend = self.backend
        if backend == "auto":
            backend = "fpsample" if points.device.type == "cpu" else "torch"
        if backend in ("fpsample", "fpsample_exact") and count > num and points.device.type == "cpu":
            idx = fps_indices_fpsample(
                points[:, :3].numpy(), num, exact=backend == "fpsample_exact", bucket_height=self.bucket_height
            )
            return points[torch.from_numpy(idx)]
        return farthest_point_sample(points, num, backend=backend, bucket_height=self.bucket_height)
