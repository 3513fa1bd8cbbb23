"""Diffusion Policy (Chi et al. 2023), CNN variant: ResNet-18 (GroupNorm) image encoder + state MLP + Conv1D UNet.

Same parts as :mod:`agents.dp3`, with the point-cloud encoder swapped for :class:`encoders.image.ImageEncoder`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from agents.dp3 import obs_shapes, policy_and_loss_parts, state_encoders
from agents.imitation import ImitationConfig
from agents.registry import AgentSpec
from agents.unet_diffusion import UNetDiffusionConfig

if TYPE_CHECKING:  # the builder imports the networks: DPConfig (and a recipe's --help) stays torch-free
    from agents.agent_parts import AgentParts
    from agents.diffusion_policy import DiffusionPolicy
    from agents.losses.diffusion_loss import DiffusionLoss


@dataclass
class DPConfig(UNetDiffusionConfig):
    """Diffusion Policy settings: the diffusion and UNet fields of :class:`UNetDiffusionConfig` (its defaults are
    DP's) plus the image encoder. ``DPConfig.paper()``: horizon 16, To 2, Ta 8, UNet 512/1024/2048, epsilon
    prediction; ``DPConfig.quick()``: the simple UNet (128/256/384, one block per level) for CPU runs."""

    image_key: str = "pixels"
    state_key: str = "agent_pos"
    crop_ratio: float = 0.9               # random (train) / centre (eval) crop, as a fraction of H and W
    image_out_dim: int = 64
    image_pool: str = "spatial_softmax"
    state_hidden_dims: tuple[int, ...] = (64, 64)
    clock_key: str | None = None          # e.g. "episode_progress": also condition on the episode clock

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 < self.crop_ratio <= 1.0:
            raise ValueError(f"crop_ratio must be in (0, 1], got {self.crop_ratio}")
        if self.image_pool not in ("spatial_softmax", "avg"):
            raise ValueError(f"image_pool must be 'spatial_softmax' or 'avg', got {self.image_pool!r}")

    @classmethod
    def paper(cls, **overrides) -> DPConfig:
        return replace(cls(), **overrides)

    @classmethod
    def quick(cls, **overrides) -> DPConfig:
        return replace(cls(down_dims=(128, 256, 384), blocks_per_level=1), **overrides)


def make_dp_agent(cfg: DPConfig, obs_spec_or_shapes, action_dim: int,
                  batch_dims: int = 0) -> tuple[DiffusionPolicy, DiffusionLoss]:
    """Build a Diffusion Policy and its loss; ``obs_spec_or_shapes`` gives ``pixels`` ``(H, W, 3)`` or
    ``(V, H, W, 3)`` and ``agent_pos`` ``(S,)``. Fit normalisers with ``policy.fit_normalizers(demos)``."""
    from agents.losses.diffusion_loss import DiffusionLoss
    from agents.unet_diffusion import make_unet_diffusion_policy
    from common.normalizer import MinMaxNormalizer
    from encoders.clock import clock_keys
    from encoders.image import ImageEncoder
    from encoders.observation import ObservationEncoder

    shapes = obs_shapes(obs_spec_or_shapes, [cfg.image_key, cfg.state_key, *clock_keys(cfg)], batch_dims)
    img, state = shapes[cfg.image_key], shapes[cfg.state_key]
    if len(img) not in (3, 4) or img[-1] != 3:
        raise ValueError(f"image shape must be (H, W, 3) or (V, H, W, 3), got {img}")
    crop = (max(1, int(img[-3] * cfg.crop_ratio)), max(1, int(img[-2] * cfg.crop_ratio)))
    encoder = ObservationEncoder(
        {
            cfg.image_key: ImageEncoder(crop if cfg.crop_ratio < 1 else None, cfg.image_out_dim, cfg.image_pool),
            **state_encoders(cfg, state[-1]),
        },
        shapes=shapes, n_obs_steps=cfg.n_obs_steps, normalizer=MinMaxNormalizer({cfg.state_key: state[-1]}),
    )
    policy = make_unet_diffusion_policy(cfg, encoder, action_dim)
    return policy, DiffusionLoss(policy)


@dataclass
class DPRunConfig(ImitationConfig):
    """One Diffusion Policy run (``recipes/dp.py``): task, demos, training, evaluation and the model."""

    agent: str = "dp"
    model: DPConfig = field(default_factory=DPConfig.quick)


DATA_KEYS = ("agent_pos", "pixels")
"""What DP's demos record: the policy's inputs (the episode clock, when on, is added by ``run_imitation``)."""


def build_agent(model: DPConfig, shapes, action_dim: int, task: str | None = None) -> AgentParts:
    """The registry's builder: Diffusion Policy and its loss from per-step ``shapes`` (nothing of the task)."""
    return policy_and_loss_parts(*make_dp_agent(model, shapes, action_dim))


AGENT = AgentSpec("dp", DPRunConfig, build_agent, DATA_KEYS)
