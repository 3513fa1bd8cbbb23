"""DiffuView's observation encoder: one camera's RGB-D frames -> UNet features -> FiLM Q-Former -> condition tokens.

``DiffuViewObservationEncoder.encode(obs)`` maps a window ``{pixels, depth, intrinsics, extrinsics[, agent_pos]}``
``[B, To, ...]`` to the policy's condition, a TensorDict ``[B]`` kept in token form (no flattening)::

    tokens       [B, To, K (+1 with state), D]   Q-Former tokens per frame (+ one min-max-normalised state token)
    instruction  [B, text_dim]                   the stored instruction embedding, repeated over the batch

which ``agents.networks.moe_transformer.TokenConditionMoENet`` hands to the MoE noise network as observation and
language tokens. The instruction embedding is a buffer (computed once when the agent is built), so a saved policy
needs no text model; it also drives the Q-Former's FiLM when that is on.

Why not ``encoders.observation.ObservationEncoder``: that one encodes each key on its own and concatenates the
features, while DiffuView sees pixels, depth and both camera matrices together (the UNet conditions on RGB-D +
Plücker rays) and injects the instruction before the tokens exist (FiLM inside the Q-Former). It keeps the
interface ``DiffusionPolicy``, ``DiffusionLoss`` and ``RecedingHorizonPolicy`` rely on: ``obs_keys``,
``n_obs_steps``, ``normalizer`` (with ``fit``) and ``encode(obs)``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch import nn

from common.normalizer import MinMaxNormalizer
from encoders.diffuview.model_config import clip_depth
from encoders.diffuview.qformer import FiLMQFormer
from encoders.diffuview.unet_encoder import DiffuViewUNetEncoder

__all__ = ["CAMERA_KEYS", "INSTRUCTION_KEY", "TOKENS_KEY", "DiffuViewObservationEncoder"]

CAMERA_KEYS = ("pixels", "depth", "intrinsics", "extrinsics")
TOKENS_KEY = "tokens"
INSTRUCTION_KEY = "instruction"
_RENAMED = ("unet_encoder.", "qformer.")
"""children that sat under ``observation.`` in checkpoints written before the two encoder classes became one."""


class DiffuViewObservationEncoder(nn.Module):
    """``encode(obs) -> TensorDict [B]`` of ``tokens [B, To, K', D]`` and ``instruction [B, text_dim]``.

    Args:
        unet_encoder: the (pretrained) multi-view UNet as a one-pass feature extractor.
        qformer: maps its multi-scale features to ``K = num_queries`` tokens of ``D = dim`` (FiLM when
            ``qformer.use_film``).
        n_obs_steps: ``To``.
        instruction_emb: ``[text_dim]`` embedding of the task's instruction (zeros when weights follow).
        state_dim: size of ``agent_pos`` for the extra state token, or None for none.
        max_depth: depth beyond it (or non-finite) counts as invalid (0).
        feature_pool: average-pool feature maps larger than this per side before the Q-Former (None: keep).
    Inputs: ``pixels`` uint8 ``[B, To, H, W, 3]`` of one camera, ``depth [B, To, H, W]``, ``intrinsics
    [B, To, 3, 3]``, ``extrinsics [B, To, 4, 4]`` (camera-to-world), ``agent_pos [B, To, S]``.
    """

    def __init__(self, unet_encoder: DiffuViewUNetEncoder, qformer: FiLMQFormer, n_obs_steps: int,
                 instruction_emb: torch.Tensor, state_dim: int | None, max_depth: float,
                 state_key: str = "agent_pos", feature_pool: int | None = None):
        super().__init__()
        if [p.in_channels for p in qformer.proj] != unet_encoder.feature_channels:
            raise ValueError(
                f"Q-Former expects feature channels {[p.in_channels for p in qformer.proj]}, the UNet encoder gives "
                f"{unet_encoder.feature_channels}"
            )
        # registration order = parameter order of the optimiser state in older checkpoints: keep it
        self.unet_encoder, self.qformer = unet_encoder, qformer
        self.n_obs_steps = n_obs_steps
        self.feature_pool = feature_pool
        self.max_depth = float(max_depth)
        self.state_key = state_key
        self.token_dim = qformer.dim
        self.register_buffer("instruction_emb", instruction_emb.detach().float().reshape(-1).clone())
        self.text_dim = int(self.instruction_emb.numel())
        self.obs_keys = list(CAMERA_KEYS) + ([state_key] if state_dim else [])
        self.normalizer = MinMaxNormalizer({state_key: state_dim} if state_dim else {})
        self.state_proj = (nn.Sequential(nn.Linear(state_dim, self.token_dim), nn.SiLU(),
                                         nn.Linear(self.token_dim, self.token_dim)) if state_dim else None)
        self.tokens_per_step = qformer.num_queries + (1 if state_dim else 0)
        self._register_load_state_dict_pre_hook(self._rename_old_keys)

    @staticmethod
    def _rename_old_keys(state_dict, prefix, *args) -> None:
        """Load checkpoints that name the UNet and Q-Former ``<prefix>observation.{unet_encoder,qformer}.*``."""
        old = prefix + "observation."
        for key in [k for k in state_dict if k.startswith(old) and k[len(old):].startswith(_RENAMED)]:
            state_dict[prefix + key[len(old):]] = state_dict.pop(key)

    def tokens(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """``[B, To, K (+1 with state), D]``: Q-Former tokens of every frame, then the state token."""
        missing = [k for k in self.obs_keys if k not in obs.keys()]  # noqa: SIM118 (TensorDict has no __contains__)
        if missing:
            raise KeyError(f"DiffuView observation needs {self.obs_keys}; missing {missing}")
        depth = obs["depth"]
        if depth.dim() != 4 or depth.shape[1] != self.n_obs_steps:
            raise ValueError(f"depth must be [B, To={self.n_obs_steps}, H, W] (one camera), got {tuple(depth.shape)}")
        b, to = depth.shape[:2]
        feats = self.unet_encoder(
            obs["pixels"].flatten(0, 1), clip_depth(depth, self.max_depth).flatten(0, 1),
            obs["intrinsics"].float().flatten(0, 1), obs["extrinsics"].float().flatten(0, 1),
        )
        if self.feature_pool is not None:
            p = self.feature_pool
            feats = [F.adaptive_avg_pool2d(f, (min(p, f.shape[-2]), min(p, f.shape[-1]))) for f in feats]
        text = self.instruction_emb.unsqueeze(0).expand(b * to, -1) if self.qformer.use_film else None
        tokens = self.qformer(feats, text).unflatten(0, (b, to))
        if self.state_proj is not None:
            state = self.normalizer.normalize(self.state_key, obs[self.state_key].float())
            tokens = torch.cat([tokens, self.state_proj(state).unsqueeze(2)], dim=2)
        return tokens

    def encode(self, obs: Mapping[str, torch.Tensor]) -> TensorDict:
        """The condition: ``TensorDict [B]`` of ``tokens`` and ``instruction`` (see the module docstring)."""
        tokens = self.tokens(obs)
        instruction = self.instruction_emb.to(tokens.dtype).unsqueeze(0).expand(tokens.shape[0], -1)
        return TensorDict({TOKENS_KEY: tokens, INSTRUCTION_KEY: instruction}, batch_size=tokens.shape[:1],
                          device=tokens.device)

    def forward(self, obs: TensorDictBase | Mapping) -> TensorDict:
        return self.encode(obs)
