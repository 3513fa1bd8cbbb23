"""``replay_episode``: re-run a stored episode's actions from its episode seed, e.g. to render other cameras.

These simulators replay exactly (tested for pixels and point clouds), so a replay returns the episode's rows in the
demo layout (``envs/demos.py``) with the observations the new ``env_kwargs`` ask for.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.demo_collection import _episode_rows, _make_env, _obs_keys
from envs.experts.base import get_sim

__all__ = ["replay_episode", "replay_in_env"]


class _ActionReplayer(TensorDictModuleBase):
    """Plays a fixed action sequence ``[L, A]``, one per call."""

    def __init__(self, actions: torch.Tensor):
        super().__init__()
        self.actions, self.t = actions, 0
        self.in_keys, self.out_keys = [], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.t >= self.actions.shape[0]:
            raise RuntimeError(f"replay asked for action {self.t} of {self.actions.shape[0]}")
        tensordict.set("action", self.actions[self.t].to(tensordict.device))
        self.t += 1
        return tensordict


def replay_episode(
    task: str,
    episode_seed: int,
    actions: torch.Tensor | np.ndarray | Sequence,
    env_kwargs: dict | None = None,
) -> TensorDict:
    """Re-run ``actions`` ``[L, A]`` from the initial state of ``episode_seed``; returns rows ``[L + 1]`` in the
    demo layout (observations re-rendered with ``env_kwargs``, e.g. other cameras)."""
    env = _make_env(task, 0, dict(env_kwargs or {}))
    try:
        return replay_in_env(env, episode_seed, actions)
    finally:
        env.close()


def replay_in_env(env, episode_seed: int, actions: torch.Tensor | np.ndarray | Sequence) -> TensorDict:
    """:func:`replay_episode` in an env already built (one env can replay many episodes: building one that
    renders takes seconds)."""
    actions = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    if actions.ndim != 2 or actions.shape[0] < 1:
        raise ValueError(f"actions must be [L, A] with L >= 1, got shape {tuple(actions.shape)}")
    env.set_next_episode_seed(int(episode_seed))
    obs_keys = _obs_keys(env)
    traj = env.rollout(actions.shape[0], _ActionReplayer(actions), auto_reset=True, break_when_any_done=False)
    if traj.shape[0] != actions.shape[0]:
        raise RuntimeError(f"replay stopped after {traj.shape[0]} of {actions.shape[0]} actions")
    started = int(get_sim(env).episode_seed)
    if started != int(episode_seed):
        raise RuntimeError(f"replay started from episode seed {started}, wanted {episode_seed}")
    return _episode_rows(traj, obs_keys, [], episode=0)
