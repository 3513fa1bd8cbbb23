"""Depth -> world-frame point cloud, and the workspace crop, as TorchRL ``Transform``s.

Both keep a **dense** cloud with a validity mask so shapes stay fixed (TorchRL specs and batching need that):

* ``DepthToPointCloud`` writes ``point_cloud`` ``[..., M, 6]`` (xyz + rgb in [0, 1]; ``[..., M, 3]`` without rgb)
  and ``point_cloud_mask`` ``[..., M]`` (bool, depth > 0), with ``M = V * H * W`` pixels of all views fused.
* ``CropPointCloud`` ands the mask with an axis-aligned box.
* ``FarthestPointSample`` (``fps.py``) then reads both and writes the final ``point_cloud`` ``[..., N, C]``.

They work on env outputs (via ``TransformedEnv``) and on any tensordict with the same keys (``transform(td)``),
e.g. replay-buffer samples with leading batch dims: the dims between the tensordict's batch dims and ``[H, W]``
are camera views.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from common.camera_geometry import backproject_depth


class ObservationStepTransform(Transform):
    """A ``Transform`` that applies one function, :meth:`_process`, to every step's and every reset's observations
    (and to a plain tensordict when called directly): the shared shape of the point-cloud transforms."""

    def _process(self, td: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._process(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._process(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._process(tensordict)


class DepthToPointCloud(ObservationStepTransform):
    """Back-project depth maps of one or more views into one world-frame cloud (dense, with a validity mask).

    Args:
        rgb: also attach the pixel colour (``pixels / 255``) to each point.
        depth_key, intrinsics_key, extrinsics_key, pixels_key: input keys.
        out_key, mask_key: output keys.
    """

    def __init__(
        self,
        rgb: bool = True,
        depth_key: str = "depth",
        intrinsics_key: str = "intrinsics",
        extrinsics_key: str = "extrinsics",
        pixels_key: str = "pixels",
        out_key: str = "point_cloud",
        mask_key: str = "point_cloud_mask",
    ) -> None:
        in_keys = [depth_key, intrinsics_key, extrinsics_key] + ([pixels_key] if rgb else [])
        super().__init__(in_keys=in_keys, out_keys=[out_key, mask_key])
        self.rgb = rgb
        self.depth_key, self.intrinsics_key, self.extrinsics_key, self.pixels_key = (
            depth_key, intrinsics_key, extrinsics_key, pixels_key,
        )
        self.out_key, self.mask_key = out_key, mask_key

    def _process(self, td: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if key not in td.keys():
                raise KeyError(f"DepthToPointCloud needs {key!r} in the tensordict (has {list(td.keys())})")
        depth = td.get(self.depth_key)
        intrinsics = td.get(self.intrinsics_key).to(depth.dtype)
        extrinsics = td.get(self.extrinsics_key).to(depth.dtype)
        batch = depth.shape[: td.batch_dims]
        points = backproject_depth(depth, intrinsics, extrinsics)  # [*B, *V, H, W, 3]
        points = points.reshape(*batch, -1, 3)
        mask = (depth > 0).reshape(*batch, -1)
        if self.rgb:
            colors = td.get(self.pixels_key).to(depth.dtype).div(255.0).reshape(*batch, -1, 3)
            points = torch.cat([points, colors], dim=-1)
        td.set(self.out_key, points)
        td.set(self.mask_key, mask)
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        depth_spec = observation_spec[self.depth_key]
        num = 1
        for s in depth_spec.shape:
            num *= s
        channels = 6 if self.rgb else 3
        observation_spec[self.out_key] = Unbounded(
            shape=(num, channels), dtype=torch.float32, device=depth_spec.device
        )
        observation_spec[self.mask_key] = Categorical(2, shape=(num,), dtype=torch.bool, device=depth_spec.device)
        return observation_spec


class CropPointCloud(ObservationStepTransform):
    """Keep only points inside the axis-aligned box ``box_min <= xyz <= box_max`` (updates the validity mask).

    Args:
        box_min, box_max: xyz corners (world frame, metres).
        in_key, mask_key: the dense cloud ``[..., M, C]`` and its mask ``[..., M]``.
    """

    def __init__(
        self,
        box_min: Sequence[float],
        box_max: Sequence[float],
        in_key: str = "point_cloud",
        mask_key: str = "point_cloud_mask",
    ) -> None:
        super().__init__(in_keys=[in_key, mask_key], out_keys=[mask_key])
        lo = torch.as_tensor(box_min, dtype=torch.float32).flatten()
        hi = torch.as_tensor(box_max, dtype=torch.float32).flatten()
        if lo.shape != (3,) or hi.shape != (3,) or bool((lo >= hi).any()):
            raise ValueError(f"crop box must be two xyz corners with min < max, got {box_min} and {box_max}")
        self.register_buffer("box_min", lo)
        self.register_buffer("box_max", hi)
        self.in_key, self.mask_key = in_key, mask_key

    def _process(self, td: TensorDictBase) -> TensorDictBase:
        xyz = td.get(self.in_key)[..., :3]
        lo, hi = self.box_min.to(xyz), self.box_max.to(xyz)
        inside = ((xyz >= lo) & (xyz <= hi)).all(-1)
        td.set(self.mask_key, td.get(self.mask_key) & inside)
        return td
