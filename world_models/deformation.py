"""DP4's deformable MLP: current Gaussians + their features + the action -> the next scene's Gaussians.

Per Gaussian the input is ``[feature, positional encoding of its mean, action embedding]`` (the action is
``a_t [B, A]``, or a chunk ``[B, T, A]`` flattened). The output deltas are applied as

* move      ``mean + max_translation * tanh(d_mu)``;
* rotate    ``normalize(normalize([1, 0, 0, 0] + d_q) * q)`` (Hamilton product, wxyz; world-frame delta);
* rescale   ``scale * exp(max_log_rescale * tanh(d_s))``;
* opacify   ``sigmoid(logit(opacity) + d_o)``;

colours are kept (DP4 deforms geometry and visibility). The last layer is zero-initialised, so the model starts
as the identity map.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from world_models.gaussian_regressor import PositionalEncoding, mlp
from world_models.gaussians import Gaussians, normalize_quaternion, quaternion_multiply


class DeformationMLP(nn.Module):
    """Predict the next Gaussians from the current ones and an action (see the module docstring).

    Args:
        feature_dim: size of the per-Gaussian features (the regressor's hidden output; 0 = none).
        action_dim: size of the (flattened) action.
        box_min, box_max: workspace box for the positional encoding of the means.
    """

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        box_min: Sequence[float] | None = None,
        box_max: Sequence[float] | None = None,
        num_frequencies: int = 6,
        hidden_dim: int = 128,
        num_layers: int = 3,
        max_translation: float = 0.1,
        max_log_rescale: float = 1.0,
    ):
        super().__init__()
        if action_dim <= 0:
            raise ValueError(f"action_dim must be positive, got {action_dim}")
        self.feature_dim, self.action_dim = int(feature_dim), int(action_dim)
        self.encoding = PositionalEncoding(num_frequencies, box_min, box_max)
        self.action_embed = nn.Sequential(nn.Linear(action_dim, hidden_dim), nn.SiLU())
        self.trunk = mlp(self.feature_dim + self.encoding.out_dim + hidden_dim, hidden_dim, num_layers)
        self.head = nn.Linear(hidden_dim, 11)  # translation 3, quaternion delta 4, log-rescale 3, opacity logit 1
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.max_translation, self.max_log_rescale = max_translation, max_log_rescale

    def forward(self, gaussians: Gaussians, features: torch.Tensor | None, action: torch.Tensor) -> Gaussians:
        """``gaussians`` ``[B, G]``, ``features [B, G, feature_dim]``, ``action [B, A]`` or ``[B, T, A]`` -> next."""
        b, g = gaussians.means.shape[:2]
        action = action.reshape(b, -1).to(gaussians.means.dtype)
        if action.shape[1] != self.action_dim:
            raise ValueError(f"action flattens to {action.shape[1]} values per sample, expected {self.action_dim}")
        parts = [self.encoding(gaussians.means)]
        if self.feature_dim:
            if features is None or features.shape != (b, g, self.feature_dim):
                got = None if features is None else tuple(features.shape)
                raise ValueError(f"features must be [B, G, {self.feature_dim}] = {[b, g, self.feature_dim]}, got {got}")
            parts.insert(0, features)
        parts.append(self.action_embed(action).unsqueeze(1).expand(b, g, -1))
        delta = self.head(self.trunk(torch.cat(parts, dim=-1)))
        means = gaussians.means + self.max_translation * torch.tanh(delta[..., 0:3])
        dq = normalize_quaternion(delta[..., 3:7] + delta.new_tensor([1.0, 0.0, 0.0, 0.0]))
        quats = quaternion_multiply(dq, gaussians.quats)
        scales = gaussians.scales * torch.exp(self.max_log_rescale * torch.tanh(delta[..., 7:10]))
        logit = torch.logit(gaussians.opacities.clamp(1e-4, 1 - 1e-4))
        opacities = torch.sigmoid(logit + delta[..., 10])
        return Gaussians(means, quats, scales, opacities, gaussians.colors)
