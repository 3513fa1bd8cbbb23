"""The one check of a Diffusion Policy timeline: ``To`` obs frames, a chunk of ``Tp`` actions, ``Ta`` executed.

The layout (docs/CONVENTIONS.md, "Training windows"): a chunk starts at the oldest observation frame ``s``, the
current step is ``t = s + To - 1`` and the executed actions are ``a_t ... a_{t+Ta-1}``, so they fit in the chunk
iff ``To - 1 + Ta <= Tp``. The window sampler, the policy and every agent's config check it here (torch-free, so
the configs and a recipe's ``--help`` import it without torch).
"""

from __future__ import annotations

__all__ = ["check_timeline"]


def check_timeline(horizon: int, n_obs_steps: int, n_action_steps: int) -> None:
    """``ValueError`` unless ``n_obs_steps >= 1``, ``n_action_steps >= 1`` and ``n_obs_steps - 1 + n_action_steps
    <= horizon`` (which implies ``horizon >= n_obs_steps``)."""
    if not (n_obs_steps >= 1 and n_action_steps >= 1 and n_obs_steps - 1 + n_action_steps <= horizon):
        raise ValueError(
            f"need n_obs_steps >= 1, n_action_steps >= 1 and n_obs_steps - 1 + n_action_steps <= horizon (the "
            f"executed actions a_t..a_t+Ta-1 inside the chunk); got To={n_obs_steps}, Ta={n_action_steps}, "
            f"Tp={horizon}"
        )
