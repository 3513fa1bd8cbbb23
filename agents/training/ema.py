"""Exponential moving average of a model's weights, kept as a full module copy for evaluation.

Why not diffusers' ``EMAModel``: it averages a list of parameters, while evaluation needs a whole module (buffers
such as normaliser statistics included) that a ``Collector`` can run next to the raw one, and whose state is saved
with safetensors like any module.

Decay schedule (Diffusion Policy / DP3): ``decay(k) = 1 - (1 + k / inv_gamma) ** -power`` clipped to
``[min_decay, max_decay]``, where ``k`` counts EMA updates so far. Float parameters are averaged; buffers and
non-float tensors are copied.
"""
from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["EMA"]


class EMA:
    """Holds ``ema.model`` (a frozen, eval-mode deep copy of ``model``) and updates it after each optimiser step."""

    def __init__(self, model: nn.Module, *, power: float = 0.75, max_decay: float = 0.9999,
                 min_decay: float = 0.0, inv_gamma: float = 1.0) -> None:
        self.source = model
        self.model = copy.deepcopy(model).eval()
        self.model.requires_grad_(False)
        self.power, self.max_decay, self.min_decay, self.inv_gamma = power, max_decay, min_decay, inv_gamma
        self.num_updates = 0

    def decay(self, k: int | None = None) -> float:
        k = self.num_updates if k is None else k
        value = 1.0 - (1.0 + k / self.inv_gamma) ** -self.power
        return float(min(max(value, self.min_decay), self.max_decay))

    @torch.no_grad()
    def update(self) -> float:
        """Move the average towards the current weights; returns the decay used."""
        d = self.decay()
        src = dict(self.source.named_parameters())
        for name, p_ema in self.model.named_parameters():
            p = src[name]
            if p_ema.dtype.is_floating_point and p.requires_grad:
                p_ema.lerp_(p.detach().to(p_ema.dtype), 1.0 - d)
            else:
                p_ema.copy_(p.detach())
        src_buffers = dict(self.source.named_buffers())
        for name, b_ema in self.model.named_buffers():
            b_ema.copy_(src_buffers[name])
        self.num_updates += 1
        return d

    def state_dict(self) -> dict:
        return {"num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self.num_updates = int(state["num_updates"])
