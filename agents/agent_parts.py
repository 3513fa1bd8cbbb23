"""``AgentParts``: what an agent's builder hands to the run (policy, loss, the keys the sampler must load, hooks).

Its own module, without torch or the training loop, so an agent module (``agents/dp3.py``, ...) can name its
builder's return type without importing ``agents.imitation``'s orchestration.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torch import nn

__all__ = ["AgentParts"]


@dataclass
class AgentParts:
    """What a recipe's ``build_agent`` returns.

    Attributes:
        policy: the module trained and evaluated (a ``DiffusionPolicy`` or anything with ``predict_action``,
            ``obs_encoder.obs_keys``, ``n_obs_steps``, ``n_action_steps``, ``horizon`` and ``fit_normalizers``).
        loss: the ``LossModule`` the trainer minimises (diffusion loss, or a ``CompositeLoss`` with auxiliaries).
        sampler_keys: observation keys the loss reads from ``("obs", key)`` (policy keys plus world-model keys).
        next_obs_keys: keys needed at ``("next_obs", key)`` (empty when no world model is trained).
        after_training: optional hook ``(run_dir, policy, loss, sampler) -> None`` (e.g. render preview PNGs).
        on_evaluation: optional hook ``(run_dir, policy, loss, sampler, step=step) -> None`` run after every
            evaluation (e.g. DP4's world-model preview at that step).
    """

    policy: nn.Module
    loss: nn.Module
    sampler_keys: Sequence[str]
    next_obs_keys: Sequence[str] = ()
    after_training: Callable[..., None] | None = None
    on_evaluation: Callable[..., None] | None = None
