"""The Conv1D-UNet diffusion settings shared by DP, DP3 and DP4: one check of the config fields and one builder.

The configs (``DPConfig``, ``DP3Config``, ``DP4Config``) keep their own fields (tyro CLIs read their names); they
share the fields used here: ``horizon``, ``n_obs_steps``, ``n_action_steps``, ``down_dims``, ``n_groups``,
``diffusion_step_embed_dim``, ``kernel_size``, ``blocks_per_level``, ``fast_short_conv``, ``num_train_timesteps``,
``num_inference_steps``, ``prediction_type``, ``beta_schedule``, ``clip_sample``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the builder imports them: the configs (and a recipe's --help) stay torch-free
    from agents.diffusion_policy import DiffusionPolicy
    from encoders.observation import ObservationEncoder

PREDICTION_TYPES = ("epsilon", "sample")
"""what the noise net predicts: the noise, or the clean action chunk (x0); ``DiffusionPolicy`` takes either."""


def check_unet_diffusion_config(cfg) -> None:
    """``ValueError`` for a bad prediction type, a horizon the UNet cannot halve ``len(down_dims) - 1`` times,
    a timeline with ``To - 1 + Ta > Tp``, or ``down_dims`` not divisible by ``n_groups`` (GroupNorm)."""
    if cfg.prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {cfg.prediction_type!r}")
    factor = 2 ** (len(cfg.down_dims) - 1)
    if cfg.horizon % factor != 0:
        raise ValueError(f"horizon {cfg.horizon} must be a multiple of {factor} for down_dims {cfg.down_dims}")
    if not (1 <= cfg.n_obs_steps and 1 <= cfg.n_action_steps
            and cfg.n_obs_steps - 1 + cfg.n_action_steps <= cfg.horizon):
        raise ValueError(
            f"need n_obs_steps - 1 + n_action_steps <= horizon, got To={cfg.n_obs_steps}, "
            f"Ta={cfg.n_action_steps}, Tp={cfg.horizon}"
        )
    if any(d % cfg.n_groups for d in cfg.down_dims):
        raise ValueError(f"down_dims {cfg.down_dims} must be divisible by n_groups={cfg.n_groups}")


def make_unet_diffusion_policy(cfg, encoder: ObservationEncoder, action_dim: int) -> DiffusionPolicy:
    """A :class:`DiffusionPolicy` over ``encoder`` with a :class:`ConditionalUnet1D` noise net, both from ``cfg``."""
    from agents.diffusion_policy import DiffusionPolicy
    from agents.networks.conditional_unet1d import ConditionalUnet1D

    net = ConditionalUnet1D(
        action_dim, encoder.out_dim, cfg.diffusion_step_embed_dim, cfg.down_dims, cfg.kernel_size, cfg.n_groups,
        fast_short_conv=cfg.fast_short_conv, blocks_per_level=cfg.blocks_per_level,
    )
    return DiffusionPolicy(
        encoder, net, action_dim, cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps,
        num_train_timesteps=cfg.num_train_timesteps, num_inference_steps=cfg.num_inference_steps,
        prediction_type=cfg.prediction_type, beta_schedule=cfg.beta_schedule, clip_sample=cfg.clip_sample,
    )
