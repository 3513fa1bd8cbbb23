"""Robot-state (proprioception) MLP encoder, ``[..., S] -> [..., hidden_dims[-1]]`` (DP3: 64-64)."""

from __future__ import annotations

import torch
from torch import nn


class StateEncoder(nn.Module):
    """Linear-ReLU layers with no activation after the last one (as DP3's ``state_mlp``)."""

    def __init__(self, in_dim: int, hidden_dims: tuple[int, ...] = (64, 64)):
        super().__init__()
        if in_dim < 1 or not hidden_dims:
            raise ValueError(f"in_dim must be >= 1 and hidden_dims non-empty, got {in_dim}, {hidden_dims}")
        layers: list[nn.Module] = []
        width = in_dim
        for i, h in enumerate(hidden_dims):
            layers.append(nn.Linear(width, h))
            if i < len(hidden_dims) - 1:
                layers.append(nn.ReLU())
            width = h
        self.mlp = nn.Sequential(*layers)
        self.in_dim = in_dim
        self.out_dim = width

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        if state.shape[-1] != self.in_dim:
            raise ValueError(f"state must be [..., {self.in_dim}], got {tuple(state.shape)}")
        return self.mlp(state.float())
