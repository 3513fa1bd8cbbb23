"""DP4's dynamic Gaussian world model (DGWM) loss: 3D reconstruction + 4D (action-conditioned) prediction.

For each (sub-)batch sample, from the current frame ``t`` (the last history frame of the window):

1. per-point features at the cropped point cloud ``("obs", "point_cloud")[:, -1]``: local features from the
   policy's point encoder and global features sampled from its voxel feature volume;
2. the Gaussian regressor turns them into ``G_t`` (one Gaussian per point);
3. **3D loss**: render ``G_t`` into the observed camera(s) and compare with the observed RGB-D (L1);
4. **4D loss** (from ``dynamics_start_step`` on): the deformation MLP maps ``G_t`` and ``a_t = action[:, To-1]``
   to ``G_{t+1}``, rendered into the next frame's camera(s) and compared with ``("next_obs", ...)``.

Both losses use only *valid* pixels: observed depth ``> 0`` and (with ``mask_to_workspace``) the back-projected
pixel inside the workspace box — the Gaussians come from the cropped cloud, so walls and floor outside the crop
are not theirs to explain. Samples with ``next_is_pad`` get no 4D loss.

Reads (batch TensorDict ``[B]``, keys settable with ``set_keys``): ``("obs", "pixels"|"depth"|"intrinsics"|
"extrinsics"|"point_cloud")`` ``[B, To, (V), ...]``, ``("next_obs", ...)`` ``[B, (V), ...]``, ``action [B, Tp, A]``,
``next_is_pad [B]`` (optional). The per-point features and the feature volume are computed on the rendered
sub-batch only, with the ``local_encoder`` / ``global_encoder`` given to the constructor (pass the policy's own
modules so the world model trains them). Returns ``loss_gaussian_rgb``, ``loss_gaussian_depth``, ``loss_dynamics_rgb``,
``loss_dynamics_depth`` (already weighted; the 4D ones are 0 before ``dynamics_start_step``) and unweighted
diagnostics (``gaussian_rgb_l1``, ..., ``dynamics_active``, ``world_model_step``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from common.camera_geometry import backproject_depth
from world_models.deformation import DeformationMLP
from world_models.gaussian_regressor import GaussianRegressor
from world_models.gaussian_renderer import render_gaussians
from world_models.gaussians import Gaussians


def _last_frame(x: torch.Tensor, frame_dims: int) -> torch.Tensor:
    """``[B, To, *frame]`` -> ``[B, *frame]`` when ``x`` has a history dim (``frame_dims`` = dims of one frame)."""
    return x[:, -1] if x.dim() == frame_dims + 2 else x


def _masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean absolute error over masked pixels (``mask`` broadcast over trailing channels)."""
    diff = (pred - target).abs()
    if diff.dim() > mask.dim():
        diff = diff.mean(-1)
    return (diff * mask).sum() / mask.sum().clamp_min(1.0)


def resize_rgbd(rgb, depth, intrinsics, size):
    """Downsample ``rgb [N, V, H, W, 3]`` (area) and ``depth [N, V, H, W]`` (mean of valid pixels; a block is valid
    when at least half of it is) to ``size = (h, w)``; scales the intrinsics to match (pixel-centre convention)."""
    n, v, h0, w0 = depth.shape
    h, w = size
    if (h, w) == (h0, w0):
        return rgb, depth, intrinsics
    rgb = F.interpolate(rgb.reshape(n * v, h0, w0, 3).permute(0, 3, 1, 2), size=(h, w), mode="area")
    rgb = rgb.permute(0, 2, 3, 1).reshape(n, v, h, w, 3)
    valid = (depth > 0).to(depth.dtype).reshape(n * v, 1, h0, w0)
    num = F.interpolate(depth.reshape(n * v, 1, h0, w0) * valid, size=(h, w), mode="area")
    den = F.interpolate(valid, size=(h, w), mode="area")
    depth = torch.where(den >= 0.5, num / den.clamp_min(1e-6), torch.zeros_like(num)).reshape(n, v, h, w)
    scale = intrinsics.new_tensor([w / w0, h / h0, 1.0]).reshape(3, 1)
    return rgb, depth, intrinsics * scale


class DynamicGaussianWorldModelLoss(LossModule):
    """DP4's DGWM auxiliary loss (see the module docstring).

    Args:
        regressor: per-point features -> Gaussians (its ``local_dim``/``global_dim`` must match the features).
        deformation: Gaussians + regressor hidden features + ``a_t`` -> next Gaussians.
        local_encoder: the per-point features (needed whenever ``regressor.local_dim > 0``): a module with
            ``forward_points(cloud) -> (per_point [B, N, C], pooled)`` (DP3's ``PointCloudEncoder``) or a callable
            returning ``[B, N, C]``.
        global_encoder: an ``encoders.voxel_encoder.VoxelEncoder`` (needed whenever ``regressor.global_dim > 0``):
            computes the feature volume and samples it at the points.
        lambda_rgb, lambda_depth: weights of the RGB and depth L1 terms; lambda_3d, lambda_4d: weights of the
            reconstruction and prediction parts (each ``loss_*`` is ``lambda_{3d|4d} * lambda_{rgb|depth} * L1``).
        dynamics_start_step: the 4D part is off before this many steps (DP4: 500); see :meth:`set_step`.
        render_subbatch: render only this many random samples per step (None = all).
        render_size: ``(h, w)`` render resolution (observations are downsampled; None = native).
        background: colour behind the Gaussians (float or RGB triple in [0, 1]).
        mask_to_workspace: only supervise pixels whose back-projection falls in ``global_encoder``'s box
            (or ``workspace_box``).
        auto_step: in training mode each forward advances the step counter by one (``set_step`` overrides it).
        train_local_encoder: False keeps the world model's gradient out of ``local_encoder`` (the policy's point
            encoder then learns from the policy's loss only; the voxel encoder and the world model's own heads still
            learn from rendering): an ablation that asks through which encoder the world model helps or hurts.
    """

    @dataclass
    class _AcceptedKeys:
        pixels: tuple = ("obs", "pixels")
        depth: tuple = ("obs", "depth")
        intrinsics: tuple = ("obs", "intrinsics")
        extrinsics: tuple = ("obs", "extrinsics")
        point_cloud: tuple = ("obs", "point_cloud")
        next_pixels: tuple = ("next_obs", "pixels")
        next_depth: tuple = ("next_obs", "depth")
        next_intrinsics: tuple = ("next_obs", "intrinsics")
        next_extrinsics: tuple = ("next_obs", "extrinsics")
        action: str = "action"
        next_is_pad: str = "next_is_pad"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        regressor: GaussianRegressor,
        deformation: DeformationMLP,
        local_encoder: nn.Module | None = None,
        global_encoder: nn.Module | None = None,
        *,
        lambda_rgb: float = 1.0,
        lambda_depth: float = 1.0,
        lambda_3d: float = 0.1,
        lambda_4d: float = 0.1,
        dynamics_start_step: int = 500,
        render_subbatch: int | None = None,
        render_size: tuple[int, int] | None = None,
        background=0.0,
        mask_to_workspace: bool = True,
        workspace_box: tuple | None = None,
        auto_step: bool = True,
        train_local_encoder: bool = True,
    ):
        super().__init__()
        if regressor.local_dim and local_encoder is None:
            raise ValueError("regressor uses per-point features (local_dim > 0): pass the policy's local_encoder")
        if regressor.global_dim and global_encoder is None:
            raise ValueError("regressor uses global features (global_dim > 0): pass the policy's global_encoder")
        if render_subbatch is not None and render_subbatch <= 0:
            raise ValueError(f"render_subbatch must be positive or None, got {render_subbatch}")
        self.regressor, self.deformation = regressor, deformation
        self.local_encoder, self.global_encoder = local_encoder, global_encoder
        self.lambda_rgb, self.lambda_depth = float(lambda_rgb), float(lambda_depth)
        self.lambda_3d, self.lambda_4d = float(lambda_3d), float(lambda_4d)
        self.dynamics_start_step = int(dynamics_start_step)
        self.render_subbatch, self.render_size = render_subbatch, render_size
        self.background = background
        self.mask_to_workspace, self.auto_step = mask_to_workspace, auto_step
        self.train_local_encoder = bool(train_local_encoder)
        if workspace_box is None and global_encoder is not None and hasattr(global_encoder, "box_min"):
            workspace_box = (global_encoder.box_min.tolist(), global_encoder.box_max.tolist())
        self.workspace_box = workspace_box
        self.register_buffer("step", torch.zeros((), dtype=torch.int64))

    def _forward_value_estimator_keys(self, **kwargs) -> None:  # no value estimator here
        pass

    @property
    def in_keys(self) -> list:
        return [getattr(self.tensor_keys, name) for name in self._AcceptedKeys.__dataclass_fields__]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_gaussian_rgb", "loss_gaussian_depth", "loss_dynamics_rgb", "loss_dynamics_depth"]

    # ---------------------------------------------------------------- schedule
    def set_step(self, step: int) -> None:
        """Tell the loss the global training step (the trainer calls this; it decides when dynamics start)."""
        self.step.fill_(int(step))

    @property
    def dynamics_active(self) -> bool:
        return int(self.step) >= self.dynamics_start_step

    # ---------------------------------------------------------------- encode hook
    def encode_points(self, batch: TensorDictBase, index: torch.Tensor | None = None):
        """Current-frame points and their features: ``(xyz [b, N, 3], rgb [b, N, 3] | None, local, global)``.

        Runs the encoders given to the constructor on the selected samples. Override this hook if a policy
        computes its features differently.
        """
        keys = self.tensor_keys
        cloud = _last_frame(batch.get(keys.point_cloud), 2)
        if index is not None:
            cloud = cloud[index]
        xyz = cloud[..., :3].float()
        rgb = cloud[..., 3:6].float() if cloud.shape[-1] >= 6 else None
        local = global_ = None
        if self.regressor.local_dim:
            with torch.set_grad_enabled(torch.is_grad_enabled() and self.train_local_encoder):
                local = (self.local_encoder.forward_points(cloud)[0] if hasattr(self.local_encoder, "forward_points")
                         else self.local_encoder(cloud))
        if self.regressor.global_dim:
            global_ = self.global_encoder.sample(self.global_encoder(cloud)[0], xyz)
        return xyz, rgb, local, global_

    # ---------------------------------------------------------------- observations
    def _frame(self, batch, index, pixels_key, depth_key, k_key, e_key, history: bool):
        """RGB ``[b, V, h, w, 3]`` in [0, 1], depth ``[b, V, h, w]``, K ``[b, V, 3, 3]``, T_c2w ``[b, V, 4, 4]``."""
        k = batch.get(k_key)
        multi = k.dim() == (5 if history else 4)
        pick = (lambda x: x[:, -1]) if history else (lambda x: x)
        pixels, depth, k, e = (pick(batch.get(key)) for key in (pixels_key, depth_key, k_key, e_key))
        if index is not None:
            pixels, depth, k, e = pixels[index], depth[index], k[index], e[index]
        if not multi:
            pixels, depth, k, e = pixels.unsqueeze(1), depth.unsqueeze(1), k.unsqueeze(1), e.unsqueeze(1)
        rgb = pixels.float() / 255.0 if pixels.dtype == torch.uint8 else pixels.float()
        rgb, depth, k = resize_rgbd(rgb, depth.float(), k.float(), self.render_size or tuple(depth.shape[-2:]))
        return rgb, depth, k, e.float()

    def _valid_mask(self, depth, k, e):
        valid = depth > 0
        if self.mask_to_workspace and self.workspace_box is not None:
            lo = depth.new_tensor(self.workspace_box[0]) - 1e-3
            hi = depth.new_tensor(self.workspace_box[1]) + 1e-3
            pts = backproject_depth(depth, k, e)
            valid &= ((pts >= lo) & (pts <= hi)).all(-1)
        return valid.to(depth.dtype)

    def _render(self, gaussians: Gaussians, k, e, size):
        return render_gaussians(gaussians, k, e, size[0], size[1], background=self.background)

    def _select(self, batch_size: int, device) -> torch.Tensor | None:
        if self.render_subbatch is None or self.render_subbatch >= batch_size:
            return None
        if self.training:
            return torch.randperm(batch_size, device=device)[: self.render_subbatch]
        return torch.arange(self.render_subbatch, device=device)

    # ---------------------------------------------------------------- loss
    def predict(self, batch: TensorDictBase, index: torch.Tensor | None = None, with_dynamics: bool = True):
        """Regress ``G_t`` (and ``G_{t+1}`` if ``with_dynamics``) for the selected samples."""
        xyz, rgb, local, global_ = self.encode_points(batch, index)
        gaussians, hidden = self.regressor(xyz, local, global_, rgb)
        next_gaussians = None
        if with_dynamics:
            obs_steps = batch.get(self.tensor_keys.point_cloud).shape[1]
            action = batch.get(self.tensor_keys.action)
            if index is not None:
                action = action[index]
            a_t = action[:, obs_steps - 1] if action.dim() == 3 else action
            next_gaussians = self.deformation(gaussians, hidden, a_t)
        return gaussians, next_gaussians

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        batch_size = tensordict.batch_size[0]
        index = self._select(batch_size, tensordict.device or tensordict.get(keys.point_cloud).device)
        dynamics = self.dynamics_active
        gaussians, next_gaussians = self.predict(tensordict, index, with_dynamics=dynamics)

        rgb, depth, k, e = self._frame(tensordict, index, keys.pixels, keys.depth, keys.intrinsics, keys.extrinsics,
                                       history=True)
        size = tuple(depth.shape[-2:])
        rendered = self._render(gaussians, k, e, size)
        valid = self._valid_mask(depth, k, e)
        rgb_l1 = _masked_l1(rendered["rgb"], rgb, valid)
        depth_l1 = _masked_l1(rendered["depth"], depth, valid)
        zero = rgb_l1.new_zeros(())
        dyn_rgb_l1 = dyn_depth_l1 = zero
        if dynamics:
            nrgb, ndepth, nk, ne = self._frame(tensordict, index, keys.next_pixels, keys.next_depth,
                                               keys.next_intrinsics, keys.next_extrinsics, history=False)
            nvalid = self._valid_mask(ndepth, nk, ne)
            pad = tensordict.get(keys.next_is_pad, None)
            if pad is not None:
                pad = pad[index] if index is not None else pad
                nvalid = nvalid * (~pad.reshape(-1).bool()).to(nvalid.dtype).reshape(-1, 1, 1, 1)
            predicted = self._render(next_gaussians, nk, ne, tuple(ndepth.shape[-2:]))
            dyn_rgb_l1 = _masked_l1(predicted["rgb"], nrgb, nvalid)
            dyn_depth_l1 = _masked_l1(predicted["depth"], ndepth, nvalid)
        if self.training and self.auto_step:
            self.step.add_(1)
        w3 = self.lambda_3d
        w4 = self.lambda_4d if dynamics else 0.0
        return TensorDict(
            {
                "loss_gaussian_rgb": w3 * self.lambda_rgb * rgb_l1,
                "loss_gaussian_depth": w3 * self.lambda_depth * depth_l1,
                "loss_dynamics_rgb": w4 * self.lambda_rgb * dyn_rgb_l1,
                "loss_dynamics_depth": w4 * self.lambda_depth * dyn_depth_l1,
                "gaussian_rgb_l1": rgb_l1.detach(),
                "gaussian_depth_l1": depth_l1.detach(),
                "dynamics_rgb_l1": dyn_rgb_l1.detach(),
                "dynamics_depth_l1": dyn_depth_l1.detach(),
                "dynamics_active": torch.tensor(float(dynamics)),
                "world_model_step": self.step.detach().clone().float(),
            },
            batch_size=[],
        )

    # ---------------------------------------------------------------- preview
    PREVIEW_COLUMNS = ("observed RGB", "rendered RGB", "observed depth", "rendered depth", "true next RGB",
                       "predicted next RGB", "true next depth", "predicted next depth")
    """what each tile of a preview row shows (``preview_frames`` values in this order)."""

    @torch.no_grad()
    def preview_frames(self, batch: TensorDictBase, max_samples: int = 4) -> list[dict[str, np.ndarray]]:
        """Per sample (first view, at the supervision size): ``{column: array}`` for :data:`PREVIEW_COLUMNS`,
        RGB ``[h, w, 3]`` float in [0, 1] and depth ``[h, w]`` in metres (0 = no depth)."""
        keys = self.tensor_keys
        n = min(max_samples, batch.batch_size[0])
        index = torch.arange(n, device=batch.get(keys.point_cloud).device)
        gaussians, next_gaussians = self.predict(batch, index, with_dynamics=True)
        rgb, depth, k, e = self._frame(batch, index, keys.pixels, keys.depth, keys.intrinsics, keys.extrinsics, True)
        nrgb, ndepth, nk, ne = self._frame(batch, index, keys.next_pixels, keys.next_depth, keys.next_intrinsics,
                                           keys.next_extrinsics, False)
        cur = self._render(gaussians, k, e, tuple(depth.shape[-2:]))
        nxt = self._render(next_gaussians, nk, ne, tuple(ndepth.shape[-2:]))
        tiles = (rgb, cur["rgb"], depth, cur["depth"], nrgb, nxt["rgb"], ndepth, nxt["depth"])
        return [{name: t[i, 0].clamp(min=0).cpu().numpy() for name, t in zip(self.PREVIEW_COLUMNS, tiles)}
                for i in range(n)]

    def render_preview(self, batch: TensorDictBase, max_samples: int = 4) -> np.ndarray:
        """A uint8 image grid ``[rows * h, 8 * w, 3]`` of :meth:`preview_frames` (columns :data:`PREVIEW_COLUMNS`;
        depth in a shared per-row grey scale, near = bright, black = invalid). Save with ``imageio.imwrite``; the
        labelled figure is ``world_models.preview_figure.save_preview_figure``."""
        rows = []
        for frames in self.preview_frames(batch, max_samples):
            depths = [frames[c] for c in self.PREVIEW_COLUMNS if c.endswith("depth")]
            valid = np.concatenate([d[d > 0] for d in depths])
            lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 1.0)
            tiles = []
            for name in self.PREVIEW_COLUMNS:
                t = frames[name]
                if name.endswith("depth"):
                    g = np.clip((hi - t) / max(hi - lo, 1e-6), 0, 1) * 0.85 + 0.15
                    t = np.repeat(np.where(t > 0, g, 0.0)[..., None], 3, axis=-1)
                tiles.append(np.clip(t, 0, 1))
            rows.append(np.concatenate(tiles, axis=1))
        return (np.concatenate(rows, axis=0) * 255).round().astype(np.uint8)


__all__ = ["DynamicGaussianWorldModelLoss", "resize_rgbd"]
