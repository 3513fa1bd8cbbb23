"""DP4's generalizable Gaussian regressor: one 3D Gaussian per observed point, from that point's features.

Per point: ``[local per-point feature, global feature sampled at xyz, positional encoding of xyz]`` -> MLP ->
bounded Gaussian parameters:

* position  ``xyz + max_offset * tanh(.)`` (Gaussians stay near the point they come from);
* scale     ``min_scale + (max_scale - min_scale) * sigmoid(.)``, starting at ``init_scale``;
* rotation  ``normalize([1, 0, 0, 0] + .)`` (wxyz; starts at identity);
* opacity   ``sigmoid(.)``, starting at ``init_opacity``;
* colour    ``sigmoid(logit(observed rgb) + .)`` when the point has a colour and ``color_residual`` is on,
  else ``sigmoid(.)``.

The head starts small (std 1e-2 weights, biases at the initial values) so the first renders are point-sized blobs
in the observed colours and gradients still reach the features from step one. A plain ``nn.Module`` taking
tensors (the DGWM loss calls it with tensors it reads from the batch); its second output, the per-point hidden
feature ``[B, N, hidden_dim]``, is what the deformation MLP conditions on.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from world_models.gaussians import Gaussians


class PositionalEncoding(nn.Module):
    """NeRF-style ``[p, sin(2^k pi p), cos(2^k pi p)]_{k<L}`` of points normalised to [-1, 1] by a box (if given)."""

    def __init__(self, num_frequencies: int = 6, box_min: Sequence[float] | None = None,
                 box_max: Sequence[float] | None = None):
        super().__init__()
        lo = torch.as_tensor(box_min if box_min is not None else (-1.0, -1.0, -1.0), dtype=torch.float32)
        hi = torch.as_tensor(box_max if box_max is not None else (1.0, 1.0, 1.0), dtype=torch.float32)
        if lo.shape != (3,) or hi.shape != (3,) or bool((lo >= hi).any()):
            raise ValueError(f"box must be two xyz triples with min < max, got {lo.tolist()}, {hi.tolist()}")
        self.register_buffer("box_min", lo)
        self.register_buffer("box_max", hi)
        self.register_buffer("freqs", (2.0 ** torch.arange(num_frequencies)) * math.pi)
        self.out_dim = 3 * (1 + 2 * num_frequencies)

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        p = 2.0 * (xyz - self.box_min) / (self.box_max - self.box_min) - 1.0
        angles = (p.unsqueeze(-1) * self.freqs).flatten(-2)
        return torch.cat((p, torch.sin(angles), torch.cos(angles)), dim=-1)


def mlp(in_dim: int, hidden_dim: int, num_layers: int) -> nn.Sequential:
    """``num_layers`` Linear + LayerNorm + SiLU blocks (the trunk of the regressor and deformation MLPs)."""
    layers: list[nn.Module] = []
    for i in range(num_layers):
        layers += [nn.Linear(in_dim if i == 0 else hidden_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.SiLU()]
    return nn.Sequential(*layers)


class GaussianRegressor(nn.Module):
    """Per-point features -> one Gaussian per point (see the module docstring).

    Args:
        local_dim: size of the local per-point features (0 = none).
        global_dim: size of the global features sampled at the points (0 = none).
        box_min, box_max: workspace box used to normalise the positional encoding.
    """

    def __init__(
        self,
        local_dim: int,
        global_dim: int,
        box_min: Sequence[float] | None = None,
        box_max: Sequence[float] | None = None,
        num_frequencies: int = 6,
        hidden_dim: int = 128,
        num_layers: int = 3,
        max_offset: float = 0.02,
        min_scale: float = 1e-3,
        max_scale: float = 0.05,
        init_scale: float = 0.01,
        init_opacity: float = 0.8,
        color_residual: bool = True,
    ):
        super().__init__()
        if not 0 < min_scale < init_scale < max_scale:
            raise ValueError(f"need 0 < min_scale < init_scale < max_scale, got {min_scale}, {init_scale}, {max_scale}")
        if not 0 < init_opacity < 1:
            raise ValueError(f"init_opacity must be in (0, 1), got {init_opacity}")
        self.local_dim, self.global_dim = int(local_dim), int(global_dim)
        self.encoding = PositionalEncoding(num_frequencies, box_min, box_max)
        self.trunk = mlp(self.local_dim + self.global_dim + self.encoding.out_dim, hidden_dim, num_layers)
        self.head = nn.Linear(hidden_dim, 14)  # offset 3, scale 3, quaternion 4, opacity 1, colour 3
        nn.init.normal_(self.head.weight, std=1e-2)
        with torch.no_grad():
            self.head.bias.zero_()
            frac = (init_scale - min_scale) / (max_scale - min_scale)
            self.head.bias[3:6] = math.log(frac / (1 - frac))
            self.head.bias[10] = math.log(init_opacity / (1 - init_opacity))
        self.max_offset, self.min_scale, self.max_scale = max_offset, min_scale, max_scale
        self.color_residual = color_residual
        self.hidden_dim = hidden_dim

    def forward(
        self,
        xyz: torch.Tensor,
        local_features: torch.Tensor | None = None,
        global_features: torch.Tensor | None = None,
        rgb: torch.Tensor | None = None,
    ) -> tuple[Gaussians, torch.Tensor]:
        """``xyz [B, N, 3]`` (+ features ``[B, N, C]``, observed ``rgb [B, N, 3]`` in [0, 1]) -> (Gaussians, hidden)."""
        parts = [self.encoding(xyz)]
        for name, feats, dim in (("local", local_features, self.local_dim), ("global", global_features, self.global_dim)):
            if dim == 0:
                continue
            if feats is None or feats.shape[:-1] != xyz.shape[:-1] or feats.shape[-1] != dim:
                got = None if feats is None else tuple(feats.shape)
                raise ValueError(f"{name} features must be [B, N, {dim}] matching xyz {tuple(xyz.shape)}, got {got}")
            parts.append(feats.to(xyz.dtype))
        hidden = self.trunk(torch.cat(parts, dim=-1))
        out = self.head(hidden)
        means = xyz + self.max_offset * torch.tanh(out[..., 0:3])
        scales = self.min_scale + (self.max_scale - self.min_scale) * torch.sigmoid(out[..., 3:6])
        quats = out[..., 6:10] + out.new_tensor([1.0, 0.0, 0.0, 0.0])
        opacities = torch.sigmoid(out[..., 10])
        if self.color_residual and rgb is not None:
            base = torch.logit(rgb.to(out.dtype).clamp(0.02, 0.98))
            colors = torch.sigmoid(base + out[..., 11:14])
        else:
            colors = torch.sigmoid(out[..., 11:14])
        return Gaussians(means, quats, scales, opacities, colors), hidden
