"""Adroit hand tasks (gymnasium-robotics ``AdroitHand*-v1``): door, hammer, pen, relocate.

The gymnasium env is used unwrapped (no TimeLimit / checker wrappers): ``MujocoTaskEnv`` truncates at
``max_episode_steps`` (200 by default) and episodes never terminate early. ``agent_pos`` is the qpos of the
robot's own joints, which come first in every Adroit model and number exactly the action dimension
(door 28, hammer 26, pen 24, relocate 30).

Note: gymnasium-robotics 1.4.2's dense reward for door/hammer/relocate rewards moving the palm away from the object
(+0.1 * distance); RL on these tasks needs a sign-fixing wrapper. ``success`` comes from ``info["success"]``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from envs.mujoco_task_env import MujocoSim
from envs.tasks import TaskSpec


def _register() -> None:
    import warnings

    import gymnasium_robotics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym.register_envs(gymnasium_robotics)


class AdroitSim(MujocoSim):
    """Simulator handle of one Adroit task (see ``MujocoSim``)."""

    def __init__(self, task: TaskSpec) -> None:
        _register()
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gym_env = gym.make(task.env_id).unwrapped
        super().__init__(gym_env)
        self.num_robot_joints = task.agent_pos_dim
        if gym_env.model.nu != task.action_dim:
            raise RuntimeError(f"{task.env_id}: model has {gym_env.model.nu} actuators, registry says {task.action_dim}")

    def reset(self, episode_seed: int) -> None:
        self.gym_env.reset(seed=int(episode_seed))

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        _, reward, _, _, info = self.gym_env.step(action)
        return float(reward), bool(info.get("success", False)), False  # Adroit never terminates early

    def agent_pos(self) -> np.ndarray:
        return self.gym_env.data.qpos[: self.num_robot_joints].astype(np.float32)
