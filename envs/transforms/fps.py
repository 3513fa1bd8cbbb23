"""Farthest point sampling (FPS): a ``Transform`` and two backends.

* CPU: the ``fpsample`` package (C++): ``bucket_fps_kdline_sampling`` (QuickFPS, default) or exact ``fps_sampling``.
* Any device (CUDA): a batched torch loop, exact FPS; used automatically for non-CPU tensors.

Both start at the first valid point (deterministic). When a cloud has fewer valid points ``n_valid`` than the target
``N``, all valid points are kept and the list is **padded by cycling through them again** (indices
``0, 1, ..., n_valid-1, 0, 1, ...`` of the valid points), so duplicates are exact copies of real points. A cloud
with no valid point gives ``N`` zero rows.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from envs.transforms.point_cloud import ObservationStepTransform

BACKENDS = ("auto", "fpsample", "fpsample_exact", "torch")


def _cyclic(valid_idx: torch.Tensor, num: int) -> torch.Tensor:
    return valid_idx[torch.arange(num, device=valid_idx.device) % valid_idx.numel()]


def fps_indices_fpsample(
    xyz: np.ndarray, num: int, exact: bool = False, bucket_height: int = 5, start_index: int = 0
) -> np.ndarray:
    """FPS of one cloud ``[P, 3]`` (all points valid) with ``fpsample``; returns int64 ``[num]`` (``num < P``)."""
    import fpsample

    xyz = np.ascontiguousarray(xyz, dtype=np.float32)
    if exact:
        idx = fpsample.fps_sampling(xyz, num, start_idx=start_index)
    else:
        height = min(int(bucket_height), max(1, len(xyz).bit_length() - 1))  # fpsample needs 2**h <= P
        idx = fpsample.bucket_fps_kdline_sampling(xyz, num, h=height, start_idx=start_index)
    return idx.astype(np.int64)


def fps_indices_torch(xyz: torch.Tensor, mask: torch.Tensor | None, num: int) -> torch.Tensor:
    """Exact batched FPS on any device: ``xyz`` ``[B, M, 3]``, ``mask`` ``[B, M]`` -> indices ``[B, num]`` into M.

    Starts at the first valid point of each cloud; padding rule as in the module docstring (rows without any valid
    point return index 0).
    """
    bsz, m, _ = xyz.shape
    if mask is None:
        mask = torch.ones(bsz, m, dtype=torch.bool, device=xyz.device)
    xyz = xyz.float()
    rows = torch.arange(bsz, device=xyz.device)
    n_valid = mask.sum(-1)
    dist = torch.where(mask, torch.full_like(xyz[..., 0], float("inf")), torch.full_like(xyz[..., 0], -1.0))
    current = mask.to(torch.int8).argmax(-1)  # first valid point
    out = torch.empty(bsz, num, dtype=torch.long, device=xyz.device)
    for i in range(num):
        out[:, i] = current
        d = (xyz - xyz[rows, current].unsqueeze(1)).square().sum(-1)
        dist = torch.where(mask, torch.minimum(dist, d), dist)
        current = dist.argmax(-1)
    short = n_valid <= num
    if bool(short.any()):  # keep every valid point once, then cycle through them again
        order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)  # valid indices first, in order
        cyc = torch.arange(num, device=xyz.device).unsqueeze(0) % n_valid.clamp_min(1).unsqueeze(1)
        out[short] = torch.gather(order, 1, cyc)[short]
    return out


def farthest_point_sample(
    points: torch.Tensor,
    num: int,
    mask: torch.Tensor | None = None,
    backend: str = "auto",
    bucket_height: int = 5,
) -> torch.Tensor:
    """Sample ``num`` points from ``points`` ``[..., M, C]`` (xyz first) with optional ``mask`` ``[..., M]``.

    Returns ``[..., num, C]``. ``backend``: ``"auto"`` (fpsample on CPU, torch elsewhere), ``"fpsample"``,
    ``"fpsample_exact"`` or ``"torch"``.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown FPS backend {backend!r}; valid: {BACKENDS}")
    if num <= 0:
        raise ValueError(f"number of points must be positive, got {num}")
    batch = points.shape[:-2]
    m, c = points.shape[-2:]
    flat = points.reshape(-1, m, c)
    fmask = None if mask is None else mask.reshape(-1, m).to(torch.bool)
    if backend == "auto":
        backend = "fpsample" if points.device.type == "cpu" else "torch"
    if backend == "torch":
        idx = fps_indices_torch(flat[..., :3], fmask, num)
        out = torch.gather(flat, 1, idx.unsqueeze(-1).expand(-1, -1, c))
        empty = None if fmask is None else ~fmask.any(-1)
    else:
        out = flat.new_zeros(flat.shape[0], num, c)
        empty = torch.zeros(flat.shape[0], dtype=torch.bool)
        xyz_np = flat[..., :3].detach().cpu().numpy()
        for b in range(flat.shape[0]):
            valid = torch.arange(m) if fmask is None else torch.nonzero(fmask[b].cpu(), as_tuple=True)[0]
            if valid.numel() == 0:
                empty[b] = True
                continue
            if valid.numel() <= num:
                sel = _cyclic(valid, num)
            else:
                local = fps_indices_fpsample(
                    xyz_np[b][valid.numpy()], num, exact=backend == "fpsample_exact", bucket_height=bucket_height
                )
                sel = valid[torch.from_numpy(local)]
            out[b] = flat[b, sel.to(flat.device)]
    if empty is not None and bool(empty.any()):
        out[empty.to(out.device)] = 0.0
    return out.reshape(*batch, num, c)


class FarthestPointSample(ObservationStepTransform):
    """Down-sample the dense, masked cloud to ``num_points`` by FPS; replaces ``point_cloud`` with ``[..., N, C]``.

    Args:
        num_points: N.
        backend: see ``farthest_point_sample``.
        bucket_height: fpsample's KD-tree height for the bucket variant.
        in_key, mask_key: the dense cloud ``[..., M, C]`` and its mask ``[..., M]`` (the mask is removed
            unless ``keep_mask``; without a mask entry all points count as valid).
        out_key: where the sampled cloud goes (default: ``in_key``).
    """

    def __init__(
        self,
        num_points: int,
        backend: str = "auto",
        bucket_height: int = 5,
        in_key: str = "point_cloud",
        mask_key: str = "point_cloud_mask",
        out_key: str | None = None,
        keep_mask: bool = False,
    ) -> None:
        if int(num_points) <= 0:
            raise ValueError(f"num_points must be positive, got {num_points}")
        if backend not in BACKENDS:
            raise ValueError(f"unknown FPS backend {backend!r}; valid: {BACKENDS}")
        out_key = out_key or in_key
        super().__init__(in_keys=[in_key, mask_key], out_keys=[out_key])
        self.num_points, self.backend, self.bucket_height = int(num_points), backend, int(bucket_height)
        self.in_key, self.mask_key, self.out_key, self.keep_mask = in_key, mask_key, out_key, keep_mask

    def _process(self, td: TensorDictBase) -> TensorDictBase:
        points = td.get(self.in_key)
        mask = td.get(self.mask_key, None)
        td.set(self.out_key, farthest_point_sample(points, self.num_points, mask, self.backend, self.bucket_height))
        if mask is not None and not self.keep_mask:
            del td[self.mask_key]
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_key]
        observation_spec[self.out_key] = Unbounded(
            shape=(self.num_points, spec.shape[-1]), dtype=spec.dtype, device=spec.device
        )
        if not self.keep_mask and self.mask_key in observation_spec.keys():
            del observation_spec[self.mask_key]
        return observation_spec
