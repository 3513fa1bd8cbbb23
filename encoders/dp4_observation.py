"""DP4's observation encoder: DP3's local point encoder + state MLP + the global voxel encoder's pooled feature.

Condition ``"condition"`` ``[B, To * D_frame + D_global]``: per frame (oldest first) ``[local pooled, state
feature]`` as :class:`ObservationEncoder` makes them, then the pooled global feature of the *current* frame
``t = To - 1`` (``global_all_frames=True`` adds one per frame instead: the 3D CNN then costs To times more).

**How the world model trains these encoders.** DP4's world-model loss needs per-point features of the local
encoder and the global feature volume at frame ``t``, with gradients into the policy's encoders. It gets them by
running *the policy's own modules* on its render sub-batch (``DynamicGaussianWorldModelLoss(local_encoder=
PointFeatures(...), global_encoder=<this encoder's GlobalVoxelEncoder>)``) rather than from tensors written into
the batch: the gradients reach the same weights either way (same function, same weights, same input), but
writing them into the batch would mean computing dense per-point features and the full feature volume for every
sample, while the world model renders only ``render_subbatch`` of them (4 of 32 in the quick preset; the volume's
upsampling head is the most expensive part of the 3D CNN). So the policy's forward is exactly DP3's encoders
plus the voxel encoder's pooled branch, in training and at inference.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from common.normalizer import MinMaxNormalizer
from encoders.observation import ObservationEncoder
from encoders.voxel_encoder import VoxelEncoder


class GlobalVoxelEncoder(VoxelEncoder):
    """:class:`VoxelEncoder` with a pooled-only entry point (skips the feature volume's upsampling head).

    ``pooled(points [..., N, 3|6]) -> [..., out_dim]`` equals ``VoxelEncoder.forward(points)[1]``;
    ``forward`` (volume + pooled, what the world model calls) is unchanged.
    """

    def pooled(self, points: torch.Tensor) -> torch.Tensor:
        batch = points.shape[:-2]
        x1 = self.down(self.stem(self.voxelize(points.reshape(-1, *points.shape[-2:]).float())))
        pooled = self.pool_head(torch.cat((x1.amax(dim=(2, 3, 4)), x1.mean(dim=(2, 3, 4))), dim=1))
        return pooled.reshape(*batch, self.out_dim)


class PointFeatures(nn.Module):
    """The policy's local encoder as the world model sees it: raw cloud ``[b, N, C]`` -> per-point features
    ``[b, N, point_dim]``, normalised first exactly as the policy's encoder does (if it normalises the cloud)."""

    def __init__(self, encoder: ObservationEncoder, key: str):
        super().__init__()
        self.encoder, self.key = encoder, key

    @property
    def point_dim(self) -> int:
        return self.encoder.encoders[self.key].point_dim

    def forward(self, cloud: torch.Tensor) -> torch.Tensor:
        if self.key in self.encoder.normalizer.dims:
            cloud = self.encoder.normalizer.normalize(self.key, cloud)
        return self.encoder.encoders[self.key].forward_points(cloud)[0]


class DP4ObservationEncoder(ObservationEncoder):
    """Args:
        encoders: ``{obs key: module}`` as for :class:`ObservationEncoder` (DP3's point encoder under
            ``point_cloud_key``, which must have ``forward_points``, and the state MLP).
        global_encoder: a :class:`GlobalVoxelEncoder` reading the *raw* (world-frame) cloud of ``point_cloud_key``.
        shapes, n_obs_steps, normalizer, obs_prefix, condition_key: as for :class:`ObservationEncoder`.
        point_cloud_key: the cloud observation (``"point_cloud"``).
        global_all_frames: a global feature for every frame (True) or for the current frame only (False).
        global_condition: put the pooled global feature into the condition (False: the condition is the local and
            state features only, while the world model still reads ``global_encoder``'s volume; an ablation).
    """

    def __init__(
        self,
        encoders: Mapping[str, nn.Module],
        global_encoder: GlobalVoxelEncoder,
        shapes: Mapping[str, tuple[int, ...]],
        n_obs_steps: int,
        normalizer: MinMaxNormalizer | None = None,
        obs_prefix: str = "obs",
        condition_key: str = "condition",
        point_cloud_key: str = "point_cloud",
        global_all_frames: bool = False,
        global_condition: bool = True,
    ):
        super().__init__(encoders, shapes, n_obs_steps, normalizer, obs_prefix, condition_key)
        if point_cloud_key not in self.encoders or not hasattr(self.encoders[point_cloud_key], "forward_points"):
            raise ValueError(f"DP4 needs a point encoder with forward_points under {point_cloud_key!r}; "
                             f"encoders: {list(self.encoders)}")
        if not isinstance(global_encoder, GlobalVoxelEncoder):
            raise TypeError(f"global_encoder must be a GlobalVoxelEncoder, got {type(global_encoder).__name__}")
        self.global_encoder = global_encoder
        self.point_cloud_key = point_cloud_key
        self.global_all_frames = global_all_frames
        self.global_condition = global_condition
        self.global_dim = global_encoder.out_dim * (n_obs_steps if global_all_frames else 1) * int(global_condition)
        self.out_dim = self.frame_dim * n_obs_steps + self.global_dim

    @property
    def local_encoder(self) -> nn.Module:
        return self.encoders[self.point_cloud_key]

    def point_features(self) -> PointFeatures:
        """The local encoder as a raw cloud -> per-point features module (for the world model)."""
        return PointFeatures(self, self.point_cloud_key)

    def encode(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``{key: [B, To, ...]}`` (raw) -> condition ``[B, out_dim]``."""
        local_and_state = super().encode(obs)
        if not self.global_condition:
            return local_and_state
        cloud = obs[self.point_cloud_key]
        glob = self.global_encoder.pooled(cloud if self.global_all_frames else cloud[:, -1])
        return torch.cat((local_and_state, glob.reshape(cloud.shape[0], -1)), dim=-1)


__all__ = ["DP4ObservationEncoder", "GlobalVoxelEncoder", "PointFeatures"]
