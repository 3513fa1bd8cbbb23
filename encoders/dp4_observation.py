"""DP4's observation encoder: DP3's local point encoder + state MLP + the global voxel encoder's pooled feature.

Per frame the condition is ``[local pooled (pc_out_dim), state feature, global pooled (voxel out_dim)]``, frames
oldest first, flattened to ``"condition"`` ``[B, To * D]`` exactly as :class:`ObservationEncoder` does.

**Carrying the world model's features (the adapter).** DP4's world-model loss reads the policy encoder's per-point
features *and* its global feature volume from the batch (``("dp4", "point_features")``, ``("dp4",
"global_volume")``) so its gradients train the encoders. :class:`DiffusionLoss` writes the second output of
``policy.encode`` at its ``point_features`` key; this encoder returns, as that second output, a *TensorDict*
``{"point_features": [B, N, C_local], "global_volume": [B, C, D, H, W]}`` (batch ``[B]``, current frame
``t = To - 1`` only, which is all the world model uses), and the DP4 builder points the diffusion loss's
``point_features`` key at ``"dp4"``. So both tensors land under ``("dp4", ...)`` with their graphs attached and
neither helper file needs a change.

**Costs.** The extras are computed only when ``world_model_features`` is on *and* the module is in training mode.
In eval mode (the EMA policy, ``predict_action``) the encoder runs exactly DP3's encoders plus the voxel encoder's
pooled branch (stem + stride-2 block + pool head): the upsampling head that makes the feature volume is skipped.
In training, frames before ``t`` use the point encoder's sparse-backward pooling; frame ``t`` runs it densely
(its per-point features are needed), and only frame ``t`` goes through the volume's upsampling head.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase

from agents.normalizer import MinMaxNormalizer
from encoders.observation import ObservationEncoder
from encoders.voxel_encoder import VoxelEncoder


class GlobalVoxelEncoder(VoxelEncoder):
    """:class:`VoxelEncoder` with a per-frame entry point that can skip the feature volume.

    ``encode_frames(points [B, T, N, 3|6], volume_of_last=False) -> (pooled [B, T, out_dim], volume of frame
    T-1 [B, feature_dim, D, H, W] or None)``. Same weights and same outputs as ``VoxelEncoder.forward``.
    """

    def _bottleneck(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x0 = self.stem(self.voxelize(flat.float()))
        return x0, self.down(x0)

    def _pool(self, x1: torch.Tensor) -> torch.Tensor:
        return self.pool_head(torch.cat((x1.amax(dim=(2, 3, 4)), x1.mean(dim=(2, 3, 4))), dim=1))

    def _volume(self, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(x1, size=x0.shape[2:], mode="trilinear", align_corners=False)
        return self.up(torch.cat((x0, up), dim=1))

    def encode_frames(self, points: torch.Tensor, volume_of_last: bool = False):
        if points.dim() != 4:
            raise ValueError(f"points must be [B, T, N, C], got {tuple(points.shape)}")
        b, t = points.shape[:2]
        x0, x1 = self._bottleneck(points.reshape(b * t, *points.shape[2:]))
        pooled = self._pool(x1).reshape(b, t, self.out_dim)
        volume = None
        if volume_of_last:
            last = torch.arange(b, device=points.device) * t + (t - 1)
            volume = self._volume(x0[last], x1[last])
        return pooled, volume


class DP4ObservationEncoder(ObservationEncoder):
    """Args:
        encoders: ``{obs key: module}`` as for :class:`ObservationEncoder` (DP3's point encoder under
            ``point_cloud_key``, which must have ``forward_points``, and the state MLP).
        global_encoder: a :class:`GlobalVoxelEncoder` reading the *raw* (world-frame) cloud of ``point_cloud_key``.
        shapes, n_obs_steps, normalizer, obs_prefix, condition_key: as for :class:`ObservationEncoder`.
        point_cloud_key: the cloud observation (``"point_cloud"``).
        world_model_features: return the ``("dp4", ...)`` TensorDict in training mode (False for the "none"
            ablation, which has no world model).
    """

    def __init__(
        self,
        encoders: Mapping[str, torch.nn.Module],
        global_encoder: GlobalVoxelEncoder,
        shapes: Mapping[str, tuple[int, ...]],
        n_obs_steps: int,
        normalizer: MinMaxNormalizer | None = None,
        obs_prefix: str = "obs",
        condition_key: str = "condition",
        point_cloud_key: str = "point_cloud",
        world_model_features: bool = True,
    ):
        super().__init__(encoders, shapes, n_obs_steps, normalizer, obs_prefix, condition_key)
        if point_cloud_key not in self.encoders or not hasattr(self.encoders[point_cloud_key], "forward_points"):
            raise ValueError(f"DP4 needs a point encoder with forward_points under {point_cloud_key!r}; "
                             f"encoders: {list(self.encoders)}")
        if not isinstance(global_encoder, GlobalVoxelEncoder):
            raise TypeError(f"global_encoder must be a GlobalVoxelEncoder, got {type(global_encoder).__name__}")
        self.global_encoder = global_encoder
        self.point_cloud_key = point_cloud_key
        self.world_model_features = world_model_features
        self.feature_dims["global"] = global_encoder.out_dim
        self.frame_dim = sum(self.feature_dims.values())
        self.out_dim = self.frame_dim * n_obs_steps
        self.out_keys = [condition_key] + (["dp4"] if world_model_features else [])

    @property
    def local_encoder(self) -> torch.nn.Module:
        return self.encoders[self.point_cloud_key]

    def encode(self, obs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, TensorDict | None]:
        """``{key: [B, To, ...]}`` (raw) -> (condition ``[B, To*D]``, ``("dp4", ...)`` TensorDict or None)."""
        extras = self.world_model_features and self.training
        to = self.n_obs_steps
        feats, per_point, batch = [], None, None
        for k in self.obs_keys:
            x = obs[k]
            if x.ndim < 2 or x.shape[1] != to or tuple(x.shape[2:]) != self.shapes[k]:
                raise ValueError(f"obs {k!r} must be [B, {to}, {', '.join(map(str, self.shapes[k]))}], "
                                 f"got {tuple(x.shape)}")
            batch = x.shape[0]
            if k in self.normalizer.dims:
                x = self.normalizer.normalize(k, x)
            enc = self.encoders[k]
            if extras and k == self.point_cloud_key:
                per_point, last = enc.forward_points(x[:, -1])
                parts = [enc(x[:, :-1].reshape(batch * (to - 1), *x.shape[2:])).reshape(batch, to - 1, -1)] \
                    if to > 1 else []
                f = torch.cat(parts + [last.unsqueeze(1)], dim=1)
            else:
                f = enc(x.reshape(batch * to, *x.shape[2:])).reshape(batch, to, -1)
            feats.append(f)
        pooled, volume = self.global_encoder.encode_frames(obs[self.point_cloud_key], volume_of_last=extras)
        feats.append(pooled)
        condition = torch.cat(feats, dim=-1).reshape(batch, -1)
        if not extras:
            return condition, None
        return condition, TensorDict({"point_features": per_point, "global_volume": volume}, batch_size=[batch])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = {k: tensordict.get(ik) for k, ik in zip(self.obs_keys, self.in_keys)}
        condition, extras = self.encode(obs)
        tensordict.set(self.condition_key, condition)
        if extras is not None:
            tensordict.set("dp4", extras)
        return tensordict


__all__ = ["DP4ObservationEncoder", "GlobalVoxelEncoder"]
