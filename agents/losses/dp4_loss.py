"""``DP4Loss``: DP4's diffusion loss plus its world-model auxiliary, with a handle on the world model.

Built by ``agents.dp4.make_dp4_agent``; kept out of ``agents.dp4`` so that module (and ``DP4Config``) imports
without torch.
"""
from __future__ import annotations

from agents.losses.composite import CompositeLoss
from world_models.dgwm_loss import DynamicGaussianWorldModelLoss

__all__ = ["DP4Loss"]


class DP4Loss(CompositeLoss):
    """:class:`CompositeLoss` (which passes ``set_step`` on to the world model, so its dynamics schedule follows
    the trainer's step exactly, also after a resume) with a handle on the world-model loss."""

    @property
    def world_model(self) -> DynamicGaussianWorldModelLoss | None:
        """The DGWM loss, or None for the ``"none"`` ablation."""
        for aux in self.auxiliaries:
            if isinstance(aux.loss_module, DynamicGaussianWorldModelLoss):
                return aux.loss_module
        return None
