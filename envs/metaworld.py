"""MetaWorld v3 tasks (all 50 of ``metaworld.ALL_V3_ENVIRONMENTS``), goal-observable, re-randomised every reset.

Built from the task's class in ``metaworld.env_dict.ALL_V3_ENVIRONMENTS`` with one ``set_task`` call carrying
MT1's task arguments (goal-observable), not through ``gym.make("Meta-World/MT1", ...)``: MT1 first draws 50 frozen
goal variants by resetting the env 100 times (~2.2 s of the ~2.5 s an env took to build), and rl4d uses none of
them. The env is used unwrapped (TorchRL's ``GymEnv`` clashes on ``env_name``; the MT1 wrappers would pick a variant
with an unseeded generator and terminate on success). ``_freeze_rand_vec = False`` and ``seeded_rand_vec = True``,
and every reset seeds the env with the episode seed, so each episode draws a fresh object/goal placement
reproducibly. Checked against the MT1 path on all 50 tasks: the same observations, rewards and success after reset
and steps (tests/test_metaworld_env.py pins one task).

``agent_pos`` = observation[0:4] (end-effector xyz + gripper opening) as float32. Episodes do not terminate on
success (like training in MetaWorld); they are truncated at ``max_episode_steps`` (200 by default; MetaWorld's
own limit of 500 is raised if a longer episode is asked for). Info values are Python floats; success is
``info["success"] > 0.5``.
"""

from __future__ import annotations

import numpy as np

from envs.mujoco_task_env import MujocoSim
from envs.tasks import TaskSpec


def build_metaworld_env(env_id: str, seed: int | None = None):
    """The unwrapped MetaWorld v3 env ``env_id``, goal-observable, drawing a new placement from its seed every reset."""
    import pickle

    from metaworld.env_dict import ALL_V3_ENVIRONMENTS, ML1_ARGS_KWARGS
    from metaworld.types import Task

    env_cls = ALL_V3_ENVIRONMENTS[env_id]
    gym_env = env_cls(reward_function_version="v2")
    if seed is not None:
        gym_env.seed(int(seed))
    task_kwargs = {k: v for k, v in ML1_ARGS_KWARGS[env_id]["kwargs"].items() if k != "task_id"}
    # MT1's task arguments with no frozen goal: randomisation is re-enabled right after
    data = dict(task_kwargs, rand_vec=None, env_cls=env_cls, partially_observable=False)
    gym_env.set_task(Task(env_name=env_id, data=pickle.dumps(data)))
    gym_env._freeze_rand_vec = False
    gym_env.seeded_rand_vec = True
    return gym_env


class MetaWorldSim(MujocoSim):
    """Simulator handle of one MetaWorld v3 task (see ``MujocoSim``); ``last_obs`` is the 39-d float64 state."""

    def __init__(self, task: TaskSpec, seed: int | None = None, max_episode_steps: int | None = None) -> None:
        gym_env = build_metaworld_env(task.env_id, seed)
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
