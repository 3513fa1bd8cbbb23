"""DiffuView observation encoder: the UNet encoder's multi-scale features -> FiLM Q-Former -> observation tokens.

``DiffuViewObservationEncoder`` takes one camera's RGB-D frames with their camera (any leading dims, e.g.
``[B, To]``) and the instruction embedding ``[B, text_dim]``, and returns ``[*lead, K, D]`` tokens (``[B, To, K, D]``
is what ``MoETransformerNoiseNet`` accepts, adding a per-frame embedding). ``make_observation_module`` wraps it as
a ``TensorDictModule`` over the project's observation keys.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from encoders.diffuview.qformer import FiLMQFormer
from encoders.diffuview.unet_encoder import DiffuViewUNetEncoder


class DiffuViewObservationEncoder(nn.Module):
    """``forward(pixels, depth, intrinsics, extrinsics, text_emb) -> [*lead, K, D]``.

    pixels ``[*lead, H, W, 3]`` uint8 (or ``[*lead, 3, H, W]`` float), depth ``[*lead, H, W]``, intrinsics
    ``[*lead, 3, 3]``, extrinsics ``[*lead, 4, 4]``, text_emb ``[B, text_dim]`` with ``B = lead[0]`` (broadcast over
    the remaining leading dims) or ``None`` when the Q-Former has no FiLM.
    """

    def __init__(self, unet_encoder: DiffuViewUNetEncoder, qformer: FiLMQFormer):
        super().__init__()
        if [p.in_channels for p in qformer.proj] != unet_encoder.feature_channels:
            raise ValueError(
                f"Q-Former expects feature channels {[p.in_channels for p in qformer.proj]}, the UNet encoder gives "
                f"{unet_encoder.feature_channels}"
            )
        self.unet_encoder, self.qformer = unet_encoder, qformer

    def forward(self, pixels, depth, intrinsics, extrinsics, text_emb=None) -> torch.Tensor:
        lead = depth.shape[:-2]

        def flat(x: torch.Tensor) -> torch.Tensor:  # fold the leading dims into one batch dim
            return x.reshape(-1, *x.shape[len(lead) :])

        feats = self.unet_encoder(flat(pixels), flat(depth), flat(intrinsics), flat(extrinsics))
        if text_emb is not None:
            if text_emb.dim() != 2 or text_emb.shape[0] != lead[0]:
                raise ValueError(f"text_emb must be [{lead[0]}, text_dim], got {tuple(text_emb.shape)}")
            text_emb = text_emb.view(lead[0], *([1] * (len(lead) - 1)), -1).expand(*lead, -1)
            text_emb = text_emb.reshape(-1, text_emb.shape[-1])
        tokens = self.qformer(feats, text_emb)
        return tokens.reshape(*lead, *tokens.shape[1:])


def make_observation_module(
    encoder: DiffuViewObservationEncoder,
    prefix: str = "obs",
    text_key: str | tuple[str, ...] | None = "instruction_emb",
    out_key: str | tuple[str, ...] = "obs_tokens",
) -> TensorDictModule:
    """``TensorDictModule`` reading ``(prefix, pixels|depth|intrinsics|extrinsics)`` and ``text_key``."""
    in_keys = [(prefix, k) for k in ("pixels", "depth", "intrinsics", "extrinsics")]
    if text_key is not None:
        in_keys.append(text_key)
    return TensorDictModule(encoder, in_keys=in_keys, out_keys=[out_key])
