"""DP3 (3D Diffusion Policy, Ze et al. 2024): point-cloud + state encoders, Conv1D UNet, diffusion loss.

Build from the parts without editing the framework, e.g. a DP3 variant with a bigger state MLP::

    from agents.diffusion_policy import DiffusionPolicy
    from agents.losses.diffusion_loss import DiffusionLoss
    from agents.networks.conditional_unet1d import ConditionalUnet1D
    from common.normalizer import MinMaxNormalizer
    from encoders.clock import ClockEncoder, clock_keys
    from encoders.observation import ObservationEncoder
    from encoders.point_cloud import PointCloudEncoder
    from encoders.state import StateEncoder

    enc = ObservationEncoder(
        {"point_cloud": PointCloudEncoder(3, 64), "agent_pos": StateEncoder(24, (128, 128))},
        shapes={"point_cloud": (512, 3), "agent_pos": (24,)}, n_obs_steps=2,
        normalizer=MinMaxNormalizer({"agent_pos": 24}),
    )
    net = ConditionalUnet1D(26, enc.out_dim, down_dims=(128, 256, 384))
    policy = DiffusionPolicy(enc, net, action_dim=26, horizon=4, n_obs_steps=2, n_action_steps=3,
                             prediction_type="sample")
    loss = DiffusionLoss(policy)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from agents.diffusion_config import PredictionType
from agents.imitation import ImitationConfig
from agents.registry import AgentSpec
from agents.unet_diffusion import UNetDiffusionConfig

if TYPE_CHECKING:  # the builders import the networks: DP3Config (and a recipe's --help) stays torch-free
    from agents.agent_parts import AgentParts
    from agents.diffusion_policy import DiffusionPolicy
    from agents.losses.diffusion_loss import DiffusionLoss


@dataclass
class DP3Config(UNetDiffusionConfig):
    """DP3 settings: :class:`UNetDiffusionConfig` with DP3's timeline (horizon 4, Ta 3) and x0 prediction, plus the
    point-cloud encoder. ``DP3Config.paper()`` follows DP3's Adroit config; ``DP3Config.quick()`` its small UNet."""

    horizon: int = 4                      # Tp: predicted actions per chunk
    n_action_steps: int = 3               # Ta: actions executed per chunk
    prediction_type: PredictionType = "sample"
    point_cloud_key: str = "point_cloud"
    state_key: str = "agent_pos"
    use_pc_color: bool = False            # xyz (3) or xyzrgb (6) into the point encoder
    normalize_point_cloud: bool = True    # min-max normalise xyz to [-1, 1] on the demos, as DP3 does
    pc_out_dim: int = 64
    pc_hidden_dims: tuple[int, ...] = (64, 128, 256)
    state_hidden_dims: tuple[int, ...] = (64, 64)
    sparse_point_backward: bool = True    # same gradients, back-prop only through max-pool winners (point_cloud)
    point_features_key: str | None = None  # retired, must stay None: kept so saved run configs still load
    clock_key: str | None = None          # e.g. "episode_progress": also condition on the episode clock

    def __post_init__(self):
        super().__post_init__()
        if self.point_features_key is not None:
            raise ValueError("point_features_key is retired: per-point features are no longer written into the "
                             "batch (DP4's world model computes its own); leave it None")

    @classmethod
    def paper(cls, **overrides) -> DP3Config:
        """DP3's Adroit settings: UNet 512/1024/2048, horizon 4, To 2, Ta 3, DDIM 10 of 100, sample prediction."""
        return replace(cls(), **overrides)

    @classmethod
    def quick(cls, **overrides) -> DP3Config:
        """DP3's simple_dp3 UNet (128/256/384, one residual block per level, 7.46M params) for CPU runs."""
        return replace(cls(down_dims=(128, 256, 384), blocks_per_level=1), **overrides)


def _shape(obs_spec_or_shapes, key: str) -> tuple[int, ...]:
    if isinstance(obs_spec_or_shapes, Mapping) and key in obs_spec_or_shapes and not hasattr(
        obs_spec_or_shapes[key], "shape"
    ):
        return tuple(obs_spec_or_shapes[key])
    try:
        entry = obs_spec_or_shapes[key]
    except KeyError:
        raise KeyError(f"observation {key!r} not found; available: {list(obs_spec_or_shapes.keys())}") from None
    shape = tuple(entry.shape) if hasattr(entry, "shape") else tuple(entry)
    return shape


def obs_shapes(obs_spec_or_shapes, keys, batch_dims: int = 0) -> dict[str, tuple[int, ...]]:
    """Per-step shapes ``{key: shape}`` from an env ``observation_spec`` (drop ``batch_dims`` leading dims) or a
    dict of shapes."""
    return {k: _shape(obs_spec_or_shapes, k)[batch_dims:] for k in keys}


def state_encoders(cfg, state_dim: int) -> dict:
    """The low-dimensional encoders of DP, DP3 and DP4: the state MLP under ``cfg.state_key`` and, when
    ``cfg.clock_key`` is set, a :class:`ClockEncoder` of the episode clock under it (not normalised: it is in
    [0, 1] already)."""
    from encoders.clock import ClockEncoder
    from encoders.state import StateEncoder

    encoders = {cfg.state_key: StateEncoder(state_dim, cfg.state_hidden_dims)}
    if cfg.clock_key is not None:
        encoders[cfg.clock_key] = ClockEncoder()
    return encoders


def make_dp3_agent(cfg: DP3Config, obs_spec_or_shapes, action_dim: int,
                   batch_dims: int = 0) -> tuple[DiffusionPolicy, DiffusionLoss]:
    """Build a DP3 policy and its loss. ``obs_spec_or_shapes``: ``env.observation_spec`` or
    ``{"point_cloud": (N, 3 or 6), "agent_pos": (S,)}``; ``batch_dims``: env batch dims to drop from the spec.
    Fit the normalisers afterwards: ``policy.fit_normalizers(demos)``."""
    from agents.losses.diffusion_loss import DiffusionLoss
    from agents.unet_diffusion import make_unet_diffusion_policy
    from common.normalizer import MinMaxNormalizer
    from encoders.clock import clock_keys
    from encoders.observation import ObservationEncoder
    from encoders.point_cloud import PointCloudEncoder

    shapes = obs_shapes(obs_spec_or_shapes, [cfg.point_cloud_key, cfg.state_key, *clock_keys(cfg)], batch_dims)
    pc_shape, state_shape = shapes[cfg.point_cloud_key], shapes[cfg.state_key]
    channels = 6 if cfg.use_pc_color else 3
    if len(pc_shape) != 2 or pc_shape[1] < channels:
        raise ValueError(f"point cloud shape must be (N, >= {channels}), got {pc_shape}")
    norm_dims = {cfg.state_key: state_shape[-1]}
    if cfg.normalize_point_cloud:
        norm_dims[cfg.point_cloud_key] = 3
    encoder = ObservationEncoder(
        {
            cfg.point_cloud_key: PointCloudEncoder(channels, cfg.pc_out_dim, cfg.pc_hidden_dims,
                                                       cfg.sparse_point_backward),
            **state_encoders(cfg, state_shape[-1]),
        },
        shapes=shapes, n_obs_steps=cfg.n_obs_steps, normalizer=MinMaxNormalizer(norm_dims),
    )
    policy = make_unet_diffusion_policy(cfg, encoder, action_dim)
    return policy, DiffusionLoss(policy)


@dataclass
class DP3RunConfig(ImitationConfig):
    """One DP3 run (``recipes/dp3.py``): task, demos, training, evaluation and the model."""

    agent: str = "dp3"
    model: DP3Config = field(default_factory=DP3Config.quick)


DATA_KEYS = ("agent_pos", "point_cloud")
"""What DP3's demos record: the policy's inputs (the episode clock, when on, is added by ``run_imitation``)."""


def policy_and_loss_parts(policy, loss) -> AgentParts:
    """``AgentParts`` of an agent without auxiliary losses: the sampler reads exactly the policy's inputs."""
    from agents.agent_parts import AgentParts

    return AgentParts(policy, loss, sampler_keys=policy.obs_encoder.obs_keys)


def build_agent(model: DP3Config, shapes, action_dim: int, task: str | None = None) -> AgentParts:
    """The registry's builder: DP3's policy and loss from per-step ``shapes`` (DP3 needs nothing of the task)."""
    return policy_and_loss_parts(*make_dp3_agent(model, shapes, action_dim))


AGENT = AgentSpec("dp3", DP3RunConfig, build_agent, DATA_KEYS)
