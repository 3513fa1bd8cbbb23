"""Episode-clock encoder: the fraction of the episode elapsed, ``[..., 1]`` in [0, 1] -> ``[..., out_dim]``.

Why a clock: a scripted expert that switches phases on timers (Adroit hammer: squeeze until step 45, strike at
step ~95) holds near-static states before a switch, where the observation alone cannot say when to move on; a
policy conditioned on the step count can. The scalar goes through Fourier features (sin/cos at 1, 2, 4, ...
cycles per episode, so a sharp phase switch is a simple function of them) and one linear layer.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class ClockEncoder(nn.Module):
    """``[..., 1]`` elapsed fraction -> ``[..., out_dim]``: ``Linear([t, sin(2^k pi t), cos(2^k pi t)]_k)``."""

    def __init__(self, num_frequencies: int = 6, out_dim: int = 32):
        super().__init__()
        if num_frequencies < 1 or out_dim < 1:
            raise ValueError(f"num_frequencies and out_dim must be >= 1, got {num_frequencies}, {out_dim}")
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(num_frequencies, dtype=torch.float32),
                             persistent=False)
        self.proj = nn.Linear(1 + 2 * num_frequencies, out_dim)
        self.out_dim = out_dim

    def forward(self, progress: torch.Tensor) -> torch.Tensor:
        if progress.shape[-1] != 1:
            raise ValueError(f"progress must be [..., 1], got {tuple(progress.shape)}")
        t = progress.float()
        angles = t * self.freqs
        return self.proj(torch.cat([t, angles.sin(), angles.cos()], dim=-1))


def clock_keys(cfg) -> tuple[str, ...]:
    """``(cfg.clock_key,)`` when a model config reads the episode clock, else ``()`` (configs without the field
    included): the extra observation key its encoder and its demos need."""
    key = getattr(cfg, "clock_key", None)
    return () if key is None else (key,)
