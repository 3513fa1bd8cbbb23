"""DeepMind Control Suite tasks (``dmc/<domain>-<task>``, table in ``envs/dmc_tasks.py``) behind ``make_env``.

What TorchRL's ``DMControlEnv`` does here: it checks the domain/task pair against dm_control's suite and builds
the task (``suite.load`` with our ``task_kwargs``), and its converted ``action_spec`` gives the action bounds.
What rl4d adds on top (the same keys and conventions as the other MuJoCo suites, through ``MujocoTaskEnv``):

* ``agent_pos`` = qpos then qvel of the actuated joints only (``DMControlEnv`` writes dm_control's whole
  observation dict, object and target state included);
* ``pixels``, metric z-``depth``, ``intrinsics``, OpenCV camera-to-world ``extrinsics`` and the world-frame cropped,
  FPS-sampled ``point_cloud``, rendered by rl4d's one-pass ``MujocoRGBDRenderer`` on the dm_control physics'
  ``model``/``data`` (``DMControlEnv(from_pixels=True)`` gives RGB only, through ``physics.render``, which needs a
  second call for depth; measured 11.5x slower per 84x84 RGB-D step, docs/envs.md);
* ``success`` from the reward (``reward >= DMCTask.success_reward``), ``instruction``, ``set_camera_shift``;
* rl4d's seeding: every reset reseeds the task's random state with the episode seed (as ``DMControlEnv.set_seed``
  does, but per episode), so ``set_next_episode_seed`` replays an episode's initial state;
* no time limit inside dm_control (``time_limit=inf``): ``TaskEnv`` truncates at ``max_episode_steps``.

The simulator is stepped through the dm_control environment directly (``DMControlEnv.step`` would build a
TensorDict of the full observation every step that rl4d throws away). Experts read ``sim.physics`` (dm_control's
named access, e.g. ``physics.named.data.geom_xpos["finger"]``), ``sim.dm_env`` (its task) and ``sim.model`` /
``sim.data`` (the raw ``mujoco`` structs the renderer uses).

Note: the renderer sizes the model's offscreen buffer to the image size, so ``sim.physics.render`` at a larger size
needs ``sim.model.vis.global_.offwidth`` / ``offheight`` raised first.
"""

from __future__ import annotations

import numpy as np

from envs.dmc_tasks import DMCTask, dmc_task
from envs.mujoco_task_env import MujocoSim
from envs.tasks import TaskSpec


class DMCSim(MujocoSim):
    """Simulator handle of one dm_control task (see ``MujocoSim``); ``gym_env`` is the dm_control environment."""

    def __init__(self, task: TaskSpec) -> None:
        from torchrl.envs.libs.dm_control import DMControlEnv

        self.entry: DMCTask = dmc_task(task.name)
        self.torchrl_env = DMControlEnv(self.entry.domain, self.entry.task, time_limit=float("inf"))
        super().__init__(self.torchrl_env._env)
        model = self.model
        if model.nu != task.action_dim:
            raise RuntimeError(f"{task.name}: model has {model.nu} actuators, registry says {task.action_dim}")
        space = self.torchrl_env.action_spec.space
        self._action_low = space.low.numpy().astype(np.float64)
        self._action_high = space.high.numpy().astype(np.float64)
        joint_ids = [model.joint(name).id for name in self.entry.joints]
        self._qpos_index = np.asarray([model.jnt_qposadr[j] for j in joint_ids])
        self._qvel_index = np.asarray([model.jnt_dofadr[j] for j in joint_ids])

    @property
    def dm_env(self):
        """The dm_control ``control.Environment`` (its ``task``, ``physics``, ``control_timestep()``)."""
        return self.gym_env

    @property
    def physics(self):
        return self.gym_env.physics

    @property
    def model(self):
        return self.gym_env.physics.model.ptr

    @property
    def data(self):
        return self.gym_env.physics.data.ptr

    def reset(self, episode_seed: int) -> None:
        self.gym_env.task._random = np.random.RandomState(int(episode_seed) % 2**32)
        self.gym_env.reset()

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        scaled = self._action_low + (np.asarray(action, dtype=np.float64) + 1.0) * 0.5 * (
            self._action_high - self._action_low
        )
        timestep = self.gym_env.step(scaled)
        reward = float(timestep.reward or 0.0)
        terminated = timestep.last() and timestep.discount == 0.0  # no time limit inside: only a real termination
        return reward, reward >= self.entry.success_reward, bool(terminated)

    def agent_pos(self) -> np.ndarray:
        data = self.data
        return np.concatenate([data.qpos[self._qpos_index], data.qvel[self._qvel_index]]).astype(np.float32)

    def close(self) -> None:
        self.torchrl_env.close()
