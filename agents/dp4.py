"""DP4 (4D Diffusion Policy, Liu et al. 2025): DP3 + a global voxel encoder + a dynamic Gaussian world model loss.

Policy (what runs at test time): per frame, DP3's point encoder (local, cropped cloud), the state MLP and the
pooled feature of a 3D CNN over the voxelised cloud (global) condition DP3's Conv1D diffusion UNet. Nothing else:
inference costs DP3's plus the voxel encoder's pooled branch.

Loss (training only): ``DP4Loss = CompositeLoss(DiffusionLoss, [AuxiliaryLoss(DynamicGaussianWorldModelLoss)])``.
The world model runs the policy's own local (point) and global (voxel) encoders on its render sub-batch (see
:mod:`encoders.dp4_observation` for why not through the batch), so its 3D loss (render the regressed Gaussians
into the observed view vs RGB-D) and 4D loss (deform them with ``a_t``, render into the next frame vs the next
RGB-D; on from ``dynamics_start_step``) train the policy's encoders.

Ablations (``world_model``, the paper's Adroit table): ``"none"`` (DP3 + global encoder), ``"rgb"`` (3D loss,
RGB only), ``"rgbd"`` (3D loss, RGB + depth), ``"rgbd_dynamics"`` (full DP4).

    policy, loss = make_dp4_agent(DP4Config.quick(), shapes, action_dim, get_task("adroit/hammer").workspace_box)
    policy.fit_normalizers(demos.data)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from agents.agent_parts import AgentParts
from agents.dp3 import DP3Config, obs_shapes, state_encoders
from agents.imitation import ImitationConfig
from agents.registry import AgentSpec

if TYPE_CHECKING:  # the builders import the networks: DP4Config (and a recipe's --help) stays torch-free
    from agents.diffusion_policy import DiffusionPolicy
    from agents.losses.dp4_loss import DP4Loss
    from encoders.dp4_observation import DP4ObservationEncoder
    from world_models.dgwm_loss import DynamicGaussianWorldModelLoss

WORLD_MODELS = ("none", "rgb", "rgbd", "rgbd_dynamics")
NEVER = 2**62  # "dynamics_start_step" of the ablations without dynamics


@dataclass
class DP4Config(DP3Config):
    """DP4 settings: DP3's fields plus the global encoder, the world model and its loss weights."""

    voxel_resolution: int = 20            # voxels per axis of the global grid (paper: 100)
    voxel_width: int = 16                 # stem channels of the 3D CNN
    voxel_feature_dim: int = 32           # channels of the feature volume sampled by the Gaussian regressor
    voxel_out_dim: int = 64               # pooled global feature in the policy's condition
    voxel_use_rgb: bool = True
    global_all_frames: bool = False       # a global feature per obs frame (True) or for the current frame only
    global_condition: bool = True         # the pooled global feature in the policy's condition (False: only the
    #                                       world model reads the voxel encoder, an ablation; see docs/adroit_learning.md)
    regressor_hidden_dim: int = 128
    regressor_layers: int = 3
    deformation_hidden_dim: int = 128
    deformation_layers: int = 3
    world_model: Literal["none", "rgb", "rgbd", "rgbd_dynamics"] = "rgbd_dynamics"
    lambda_rgb: float = 1.0
    lambda_depth: float = 1.0
    lambda_3d: float = 0.1
    lambda_4d: float = 0.1
    world_model_weight: float = 1.0       # AuxiliaryLoss weight on top of the lambdas
    world_model_decay_start: int | None = None  # from this step the weight falls linearly to 0 (None: never)
    world_model_decay_steps: int = 1000   # over this many steps (0: off at once); then the world model is skipped
    world_model_trains_point_encoder: bool = True  # False: its gradient stops at the point encoder (voxel CNN only)
    dynamics_start_step: int = 500        # the 4D loss is off before this step (paper: 500)
    render_subbatch: int | None = 8       # samples rendered per step (None = the whole batch)
    render_size: tuple[int, int] | None = (64, 64)  # render (and supervision) resolution; None = native

    def __post_init__(self):
        super().__post_init__()
        if self.world_model not in WORLD_MODELS:
            raise ValueError(f"world_model must be one of {WORLD_MODELS}, got {self.world_model!r}")
        for name in ("voxel_resolution", "voxel_width", "voxel_feature_dim", "voxel_out_dim", "regressor_hidden_dim",
                     "regressor_layers", "deformation_hidden_dim", "deformation_layers"):
            if getattr(self, name) < (2 if name == "voxel_resolution" else 1):
                raise ValueError(f"{name} must be positive (voxel_resolution >= 2), got {getattr(self, name)}")
        for name in ("lambda_rgb", "lambda_depth", "lambda_3d", "lambda_4d", "world_model_weight"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.global_condition and self.world_model == "none":
            raise ValueError("global_condition=False with world_model='none' leaves the voxel encoder unused (that is "
                             "DP3: run recipes/dp3.py)")
        if self.world_model_decay_steps < 0:
            raise ValueError(f"world_model_decay_steps must be >= 0, got {self.world_model_decay_steps}")
        if self.world_model_decay_start is not None and self.world_model_decay_start < 0:
            raise ValueError(f"world_model_decay_start must be >= 0 or None, got {self.world_model_decay_start}")
        if self.dynamics_start_step < 0:
            raise ValueError(f"dynamics_start_step must be >= 0, got {self.dynamics_start_step}")
        if self.render_subbatch is not None and self.render_subbatch < 1:
            raise ValueError(f"render_subbatch must be >= 1 or None, got {self.render_subbatch}")
        if self.render_size is not None:
            self.render_size = tuple(int(s) for s in self.render_size)
            if len(self.render_size) != 2 or min(self.render_size) < 4:
                raise ValueError(f"render_size must be (h, w) with both >= 4 or None, got {self.render_size}")

    @classmethod
    def paper(cls, **overrides) -> DP4Config:
        """The paper's settings: DP3's Adroit UNet (512/1024/2048), horizon 4, To 2, Ta 3, DDIM 10 of 100.

        The paper's global grid is 100^3; we use 64^3 (a 100^3 grid costs ~4 s fwd+bwd at batch 8 on a CPU and
        ~16x the memory of 40^3 on a GPU; pass ``voxel_resolution=100`` for the paper's). Render 84 px (the
        observation size), 8 rendered samples per step of a batch of 32 (see the recipes' ``paper`` presets).
        """
        return replace(cls(voxel_resolution=64, render_subbatch=8, render_size=None), **overrides)

    @classmethod
    def quick(cls, **overrides) -> DP4Config:
        """CPU minutes: DP3's small UNet (128/256/384, one block per level), a 12^3 grid, 2 renders of 32x32 per
        step, dynamics after 150 steps, smaller world-model MLPs. A DP4 step then costs ~1.4x DP3's at batch 32
        (``benchmarks/dp4_step.py``; 3D convolutions are slow on a CPU: a 16^3 grid costs ~1.8x)."""
        return replace(
            cls(down_dims=(128, 256, 384), blocks_per_level=1, voxel_resolution=12, voxel_width=8,
                voxel_feature_dim=16, voxel_out_dim=64, regressor_hidden_dim=64, regressor_layers=2,
                deformation_hidden_dim=64, deformation_layers=2, render_subbatch=2, render_size=(32, 32),
                dynamics_start_step=150),
            **overrides,
        )


def world_model_keys(cfg: DP4Config) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(extra obs keys, next_obs keys)`` the world model reads (both empty for ``world_model="none"``)."""
    if cfg.world_model == "none":
        return (), ()
    rgbd = ("pixels", "depth", "intrinsics", "extrinsics")
    return rgbd, rgbd


def make_dp4_agent(cfg: DP4Config, obs_spec_or_shapes, action_dim: int,
                   task_box: tuple[Sequence[float], Sequence[float]],
                   batch_dims: int = 0) -> tuple[DiffusionPolicy, DP4Loss]:
    """Build a DP4 policy and its loss.

    Args:
        cfg: :class:`DP4Config`.
        obs_spec_or_shapes: ``env.observation_spec`` or ``{"point_cloud": (N, 6), "agent_pos": (S,), ...}``;
            the cloud must have rgb (``[N, 6]``) when ``voxel_use_rgb`` or the world model is on.
        action_dim: A.
        task_box: ``(workspace_min, workspace_max)`` of the task (``get_task(name).workspace_box``), the crop box
            that bounds the voxel grid and the Gaussians.
        batch_dims: env batch dims to drop from a spec.
    Fit the normalisers afterwards: ``policy.fit_normalizers(demos)``.
    """
    from agents.losses.composite import AuxiliaryLoss
    from agents.losses.diffusion_loss import DiffusionLoss
    from agents.losses.dp4_loss import DP4Loss
    from agents.unet_diffusion import make_unet_diffusion_policy
    from common.normalizer import MinMaxNormalizer
    from encoders.clock import clock_keys
    from encoders.dp4_observation import DP4ObservationEncoder, GlobalVoxelEncoder
    from encoders.point_cloud import PointCloudEncoder

    shapes = obs_shapes(obs_spec_or_shapes, [cfg.point_cloud_key, cfg.state_key, *clock_keys(cfg)], batch_dims)
    pc_shape, state_shape = shapes[cfg.point_cloud_key], shapes[cfg.state_key]
    channels = 6 if cfg.use_pc_color else 3
    needs_rgb = cfg.voxel_use_rgb or cfg.world_model != "none"
    if len(pc_shape) != 2 or pc_shape[1] < max(channels, 6 if needs_rgb else 3):
        raise ValueError(f"point cloud shape must be (N, 6) (xyz + rgb, make_env(point_cloud_rgb=True)) for DP4 "
                         f"with voxel_use_rgb or a world model, got {pc_shape}")
    box_min, box_max = (tuple(float(v) for v in b) for b in task_box)
    norm_dims = {cfg.state_key: state_shape[-1]}
    if cfg.normalize_point_cloud:
        norm_dims[cfg.point_cloud_key] = 3
    local = PointCloudEncoder(channels, cfg.pc_out_dim, cfg.pc_hidden_dims, cfg.sparse_point_backward)
    glob = GlobalVoxelEncoder(box_min, box_max, cfg.voxel_resolution, cfg.voxel_use_rgb, cfg.voxel_width,
                              cfg.voxel_feature_dim, cfg.voxel_out_dim)
    encoder = DP4ObservationEncoder(
        {cfg.point_cloud_key: local, **state_encoders(cfg, state_shape[-1])},
        glob, shapes=shapes, n_obs_steps=cfg.n_obs_steps, normalizer=MinMaxNormalizer(norm_dims),
        point_cloud_key=cfg.point_cloud_key, global_all_frames=cfg.global_all_frames,
        global_condition=cfg.global_condition,
    )
    policy = make_unet_diffusion_policy(cfg, encoder, action_dim)
    diffusion = DiffusionLoss(policy)
    auxiliaries: list[AuxiliaryLoss] = []
    if cfg.world_model != "none":
        auxiliaries.append(AuxiliaryLoss(make_world_model_loss(cfg, encoder, action_dim, (box_min, box_max)),
                                         weight=cfg.world_model_weight, decay_start=cfg.world_model_decay_start,
                                         decay_steps=cfg.world_model_decay_steps))
    return policy, DP4Loss(diffusion, auxiliaries)


def make_world_model_loss(cfg: DP4Config, encoder: DP4ObservationEncoder, action_dim: int,
                          box: tuple[Sequence[float], Sequence[float]]) -> DynamicGaussianWorldModelLoss:
    """The DGWM loss of an ablation mode, on the policy's own local (point) and global (voxel) encoders."""
    from world_models.deformation import DeformationMLP
    from world_models.dgwm_loss import DynamicGaussianWorldModelLoss
    from world_models.gaussian_regressor import GaussianRegressor

    local, glob = encoder.point_features(), encoder.global_encoder
    regressor = GaussianRegressor(local.point_dim, glob.feature_dim, box[0], box[1],
                                  hidden_dim=cfg.regressor_hidden_dim, num_layers=cfg.regressor_layers)
    deformation = DeformationMLP(regressor.hidden_dim, action_dim, box[0], box[1],
                                 hidden_dim=cfg.deformation_hidden_dim, num_layers=cfg.deformation_layers)
    dynamics = cfg.world_model == "rgbd_dynamics"
    return DynamicGaussianWorldModelLoss(
        regressor, deformation, local, glob,
        lambda_rgb=cfg.lambda_rgb, lambda_depth=0.0 if cfg.world_model == "rgb" else cfg.lambda_depth,
        lambda_3d=cfg.lambda_3d, lambda_4d=cfg.lambda_4d if dynamics else 0.0,
        dynamics_start_step=cfg.dynamics_start_step if dynamics else NEVER,
        render_subbatch=cfg.render_subbatch, render_size=cfg.render_size,
        train_local_encoder=cfg.world_model_trains_point_encoder,
    )


DATA_KEYS = ("agent_pos", "point_cloud", "pixels", "depth", "intrinsics", "extrinsics")
"""What DP4's demos record: the policy's inputs plus the RGB-D views and cameras its world model renders into."""


def world_model_preview(loss: DP4Loss, batch, max_samples: int = 4):
    """uint8 image grid ``[rows * h, 8 * w, 3]`` of the world model on a window ``batch`` (see
    ``DynamicGaussianWorldModelLoss.render_preview``); it runs the policy encoders it was trained with."""
    wm = loss.world_model
    if wm is None:
        raise ValueError("this DP4 loss has no world model (world_model='none')")
    was_training = wm.training
    wm.eval()
    try:
        return wm.render_preview(batch, max_samples=max_samples)
    finally:
        wm.train(was_training)


def save_world_model_preview(run_dir, policy, loss: DP4Loss, sampler, samples: int = 4, step: int | None = None):
    """``AgentParts.after_training`` / ``on_evaluation`` hook: ``<run_dir>/world_model_preview.png``, a labelled
    figure (``world_models.preview_figure``) of the world model on windows spread across the demos: observed |
    rendered RGB and depth, true | predicted next RGB and depth, with per-tile L1 and a depth colour bar in metres.
    With ``step`` (at an evaluation) a copy goes to ``<run_dir>/eval/world_model_step_<step>.png`` too. Returns the
    path (None without a world model)."""
    import shutil

    import torch

    from world_models.preview_figure import save_preview_figure

    wm = loss.world_model
    if wm is None:
        return None
    windows = torch.linspace(0, sampler.num_windows - 1, samples).round().long()
    was_training = wm.training
    wm.eval()
    try:
        frames = wm.preview_frames(sampler.batch(windows), max_samples=samples)
    finally:
        wm.train(was_training)
    label = f"step {step}" if step is not None else "after training"
    path = save_preview_figure(frames, wm.PREVIEW_COLUMNS, Path(run_dir) / "world_model_preview.png",
                               title=f"DP4 world model, {label} (rows: demo windows spread over the episodes)")
    if step is not None:
        (Path(run_dir) / "eval").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, Path(run_dir) / "eval" / f"world_model_step_{step:08d}.png")
    else:
        print(f"[rl4d] world-model preview: {path}")
    return path


def build_agent(model: DP4Config, shapes, action_dim: int, task: str) -> AgentParts:
    """The registry's builder: policy and loss (the voxel grid and the Gaussians bounded by ``task``'s workspace
    box), the sampler's obs and next-obs keys, and the preview hook."""
    from envs.tasks import get_task  # the registry imports the simulators: only once a run starts

    policy, loss = make_dp4_agent(model, shapes, action_dim, get_task(task).workspace_box)
    extra, next_keys = world_model_keys(model)
    keys = list(dict.fromkeys([*policy.obs_encoder.obs_keys, *extra]))
    return AgentParts(policy, loss, sampler_keys=keys, next_obs_keys=next_keys,
                      after_training=save_world_model_preview, on_evaluation=save_world_model_preview)


@dataclass
class DP4RunConfig(ImitationConfig):
    """One DP4 run (``recipes/dp4.py``): task, demos, training, evaluation and the model."""

    agent: str = "dp4"
    model: DP4Config = field(default_factory=DP4Config.quick)


AGENT = AgentSpec("dp4", DP4RunConfig, build_agent, DATA_KEYS)


def __getattr__(name: str):
    """``DP4Loss`` lives in ``agents.losses.dp4_loss`` (it needs torch); it loads on first use from here too."""
    if name == "DP4Loss":
        from agents.losses.dp4_loss import DP4Loss

        return DP4Loss
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AGENT",
    "DATA_KEYS",
    "WORLD_MODELS",
    "DP4Config",
    "DP4Loss",
    "DP4RunConfig",
    "build_agent",
    "make_dp4_agent",
    "make_world_model_loss",
    "save_world_model_preview",
    "world_model_keys",
    "world_model_preview",
]
