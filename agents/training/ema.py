"""Exponential moving average of a model's weights, kept as a full module copy for evaluation.

PyTorch's ``AveragedModel`` does the averaging (a deep copy; each update lerps the parameters towards the source's
and copies its buffers, e.g. normaliser statistics); this class adds the decay schedule of Diffusion Policy / DP3:
``decay(k) = 1 - (1 + k / inv_gamma) ** -power`` clipped to ``[min_decay, max_decay]``, ``k`` counting the updates
so far, and ``decay(0) = 0`` (the first update copies the weights, as Diffusion Policy's does). Not diffusers' ``EMAModel``
(same schedule): it averages a list of parameters, and evaluation needs a whole module with the source's buffers.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

__all__ = ["EMA"]


class EMA:
    """Holds ``ema.model`` (a frozen, eval-mode deep copy of ``model``) and updates it after each optimiser step."""

    def __init__(self, model: nn.Module, *, power: float = 0.75, max_decay: float = 0.9999,
                 min_decay: float = 0.0, inv_gamma: float = 1.0) -> None:
        self.source = model
        self._averaged = AveragedModel(model, use_buffers=False)  # use_buffers=False: buffers copied, not averaged
        self.model = self._averaged.module.eval()
        self.model.requires_grad_(False)
        self.power, self.max_decay, self.min_decay, self.inv_gamma = power, max_decay, min_decay, inv_gamma

    @property
    def num_updates(self) -> int:
        """EMA updates so far (AveragedModel's ``n_averaged``, a CPU counter: reading it does not sync a GPU)."""
        return int(self._averaged.n_averaged)

    def decay(self, k: int | None = None) -> float:
        k = self.num_updates if k is None else k
        if k == 0:
            return 0.0
        value = 1.0 - (1.0 + k / self.inv_gamma) ** -self.power
        return float(min(max(value, self.min_decay), self.max_decay))

    @torch.no_grad()
    def update(self) -> float:
        """Move the average towards the current weights; returns the decay used."""
        d = self.decay()
        self._averaged.multi_avg_fn = get_ema_multi_avg_fn(d)
        self._averaged.update_parameters(self.source)
        return d

    def state_dict(self) -> dict:
        return {"num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self._averaged.n_averaged.fill_(int(state["num_updates"]))
