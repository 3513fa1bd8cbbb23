"""``MoEBalanceLoss``: the load-balancing term of a mixture-of-experts noise network, as a loss entry.

DiffuView's loss is ``CompositeLoss(DiffusionLoss(policy), [AuxiliaryLoss(MoEBalanceLoss(net), weight)])``: the
diffusion loss runs the noise network with gradients on the batch, and this module then returns the Switch-style
balance term of that very forward pass (``net.last_aux["moe_balance"]``, 1 when perfectly balanced), so its
gradient reaches the routers.
"""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase
from torch import nn

__all__ = ["MoEBalanceLoss"]


class MoEBalanceLoss(nn.Module):
    """``loss_moe_balance`` (and the detached ``moe_balance`` diagnostic) from ``net.last_aux`` of ``net``'s last
    training forward pass; must follow the loss that ran it, on the same batch (``net``: a
    ``MoETransformerNoiseNet``)."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        balance = self.net.last_aux.get("moe_balance")
        if balance is None:
            raise RuntimeError("the MoE noise network has not run yet: MoEBalanceLoss must follow DiffusionLoss")
        return TensorDict({"loss_moe_balance": balance, "moe_balance": balance.detach()}, batch_size=[])
