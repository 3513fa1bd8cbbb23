"""MetaWorld v3 tasks (all 50 of ``metaworld.ALL_V3_ENVIRONMENTS``), goal-observable, re-randomised every reset.

Built with ``gym.make("Meta-World/MT1", env_name=..., seed=...)`` and used unwrapped (TorchRL's ``GymEnv`` clashes
on ``env_name``; the MT1 wrappers would pick one of 50 frozen variants with an unseeded generator and terminate on
success). Instead: ``_freeze_rand_vec = False`` and ``seeded_rand_vec = True``, and every reset seeds the env with
the episode seed, so each episode draws a fresh object/goal placement reproducibly.

``agent_pos`` = observation[0:4] (end-effector xyz + gripper opening) as float32. Episodes do not terminate on
success (like training in MetaWorld); they are truncated at ``max_episode_steps`` (200 by default; MetaWorld's
own limit of 500 is raised if a longer episode is asked for). Info values are Python floats; success is
``info["success"] > 0.5``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.mujoco_task_env import MujocoSim
from envs.tasks import TaskSpec


class MetaWorldSim(MujocoSim):
    """Simulator handle of one MetaWorld v3 task (see ``MujocoSim``); ``last_obs`` is the 39-d float64 state."""

    def __init__(self, task: TaskSpec, seed: int | None = None, max_episode_steps: int | None = None) -> None:
        import warnings

        import metaworld  # noqa: F401  (registers the Meta-World/* ids)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            wrapped = gym.make("Meta-World/MT1", env_name=task.env_id, seed=seed)
        gym_env = wrapped.unwrapped
        gym_env.set_task(wrapped.get_wrapper_attr("tasks")[0])  # any variant: randomisation is re-enabled below
        gym_env._freeze_rand_vec = False
        gym_env.seeded_rand_vec = True
        gym_env._partially_observable = False
        steps = int(max_episode_steps or task.max_episode_steps)
        gym_env.max_path_length = max(int(gym_env.max_path_length), steps)
        super().__init__(gym_env)
        self.last_obs: np.ndarray | None = None

    def reset(self, episode_seed: int) -> None:
        self.gym_env.seed(int(episode_seed))
        self.last_obs, _ = self.gym_env.reset()

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        self.last_obs, reward, _, _, info = self.gym_env.step(action.astype(np.float32))
        return float(reward), float(info.get("success", 0.0)) > 0.5, False

    def agent_pos(self) -> np.ndarray:
        return np.asarray(self.last_obs[:4], dtype=np.float32)
