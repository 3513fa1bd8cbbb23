"""``DiffusionLoss``: the denoising loss of a :class:`~agents.diffusion_policy.DiffusionPolicy` on a window batch.

Reads ``("obs", key)`` ``[B, To, ...]``, ``action`` ``[B, Tp, A]`` and ``action_is_pad`` ``[B, Tp]``; normalises
the actions, adds DDPM noise at a random step, and returns ``loss_diffusion``: the MSE between the network output
and its target (the noise for "epsilon", the clean actions for "sample"), averaged over non-padded steps only.
As a side effect it writes the encoder's ``condition`` (``[B, D]``, or DiffuView's token TensorDict ``[B]``) into
the batch, with gradients attached, so auxiliary losses in a :class:`~agents.losses.composite.CompositeLoss` can
read and train through it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from agents.diffusion_policy import DiffusionPolicy


class DiffusionLoss(LossModule):
    """Args:
        policy: the policy to train (a plain submodule: its weights are this loss's parameters).
        reduction: "mean" (default) over valid (non-padded) action entries.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys (rename with ``set_keys``).

        Attributes:
            obs: sub-tensordict of windowed observations ``[B, To, ...]``.
            action: clean demonstration actions ``[B, Tp, A]``.
            action_is_pad: bool ``[B, Tp]``, True where the action is padding past the episode end.
            condition: where the encoder's condition (``[B, To*D]`` or a TensorDict ``[B]``) is written.
        """

        obs: NestedKey = "obs"
        action: NestedKey = "action"
        action_is_pad: NestedKey = "action_is_pad"
        condition: NestedKey = "condition"

    default_keys = _AcceptedKeys
    out_keys: ClassVar[list[str]] = ["loss_diffusion"]

    def __init__(self, policy: DiffusionPolicy, reduction: str = "mean"):
        super().__init__()
        if reduction != "mean":
            raise ValueError(f"DiffusionLoss supports reduction='mean' only, got {reduction!r}")
        self.policy = policy
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        obs = keys.obs if isinstance(keys.obs, tuple) else (keys.obs,)
        return [(*obs, k) for k in self.policy.obs_encoder.obs_keys] + [keys.action, keys.action_is_pad]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        policy = self.policy
        obs = tensordict.get(keys.obs)
        condition = policy.encode(obs)
        tensordict.set(keys.condition, condition)

        action = policy.normalize_action(tensordict.get(keys.action).float())
        if action.shape[1:] != (policy.horizon, policy.action_dim):
            raise ValueError(
                f"{keys.action!r} must be [B, {policy.horizon}, {policy.action_dim}], got {tuple(action.shape)}"
            )
        is_pad = tensordict.get(keys.action_is_pad, None)
        valid = torch.ones(action.shape[:2], dtype=torch.bool, device=action.device) if is_pad is None else ~is_pad

        scheduler = policy.train_scheduler
        noise = torch.randn_like(action)
        t = torch.randint(0, scheduler.config.num_train_timesteps, (action.shape[0],), device=action.device)
        noisy = scheduler.add_noise(action, noise, t)
        pred = policy.noise_net(noisy, t, condition)
        target = noise if policy.prediction_type == "epsilon" else action
        err = (pred - target).pow(2).mean(-1)  # [B, Tp]
        weight = valid.to(err.dtype)
        loss = (err * weight).sum() / weight.sum().clamp_min(1.0)
        return TensorDict({"loss_diffusion": loss, "valid_action_fraction": weight.mean().detach()}, batch_size=[])
