"""The Conv1D-UNet diffusion settings shared by DP, DP3 and DP4: one config base and one builder.

``UNetDiffusionConfig`` adds the UNet's fields to :class:`agents.diffusion_config.DiffusionConfig`; ``DPConfig``
and ``DP3Config`` (and through it ``DP4Config``) inherit both, so each field is declared once and the flags stay
flat (``--model.down_dims``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from agents.diffusion_config import DiffusionConfig

if TYPE_CHECKING:  # the builder imports them: the configs (and a recipe's --help) stay torch-free
    from agents.diffusion_policy import DiffusionPolicy
    from encoders.observation import ObservationEncoder


@dataclass
class UNetDiffusionConfig(DiffusionConfig):
    """:class:`DiffusionConfig` plus the ``ConditionalUnet1D`` noise net's sizes (DP's / DP3's Adroit UNet)."""

    down_dims: tuple[int, ...] = (512, 1024, 2048)
    diffusion_step_embed_dim: int = 128
    blocks_per_level: int = 2             # residual blocks per UNet level (1 in DP3's simple_dp3)
    kernel_size: int = 5
    n_groups: int = 8
    fast_short_conv: bool = True          # same math, faster short-horizon convs (see conditional_unet1d)

    def __post_init__(self):
        super().__post_init__()
        self.down_dims = tuple(self.down_dims)
        check_unet_diffusion_config(self)


def check_unet_diffusion_config(cfg) -> None:
    """``ValueError`` for a horizon the UNet cannot halve ``len(down_dims) - 1`` times or ``down_dims`` not
    divisible by ``n_groups`` (GroupNorm); the timeline and scheduler are :class:`DiffusionConfig`'s check."""
    factor = 2 ** (len(cfg.down_dims) - 1)
    if cfg.horizon % factor != 0:
        raise ValueError(f"horizon {cfg.horizon} must be a multiple of {factor} for down_dims {cfg.down_dims}")
    if any(d % cfg.n_groups for d in cfg.down_dims):
        raise ValueError(f"down_dims {cfg.down_dims} must be divisible by n_groups={cfg.n_groups}")


def make_unet_diffusion_policy(cfg, encoder: ObservationEncoder, action_dim: int) -> DiffusionPolicy:
    """A :class:`DiffusionPolicy` over ``encoder`` with a :class:`ConditionalUnet1D` noise net, both from ``cfg``.

    The UNet is built for ``cfg.horizon``: with ``fast_short_conv`` the conv taps that at that length only ever
    multiply zero padding are not parameters (DP3's horizon 4: 7.0M -> 3.4M quick, 251M -> 85M paper; same init,
    same outputs). Checkpoints of runs written in the full layout still resume and restore: the checkpoint loader
    fits their weights, EMA weights and AdamW moments to this layout (``agents/training/checkpoint.py``)."""
    from agents.diffusion_policy import DiffusionPolicy
    from agents.networks.conditional_unet1d import ConditionalUnet1D

    net = ConditionalUnet1D(
        action_dim, encoder.out_dim, cfg.diffusion_step_embed_dim, cfg.down_dims, cfg.kernel_size, cfg.n_groups,
        fast_short_conv=cfg.fast_short_conv, blocks_per_level=cfg.blocks_per_level, horizon=cfg.horizon,
    )
    return DiffusionPolicy(
        encoder, net, action_dim, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps,
        num_train_timesteps=cfg.num_train_timesteps, num_inference_steps=cfg.num_inference_steps,
        prediction_type=cfg.prediction_type, beta_schedule=cfg.beta_schedule, clip_sample=cfg.clip_sample,
    )
