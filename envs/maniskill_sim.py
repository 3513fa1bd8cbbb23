"""Handle on one ManiSkill3 env: build it (with clear errors), reset, step, proprioception and success.

``ManiSkillSim`` is what rl4d's ManiSkill TorchRL env (``envs/maniskill_env.py``) and the motion-planning experts
(``envs/experts/maniskill.py``) share. It owns the unwrapped ManiSkill ``BaseEnv`` (``.gym_env``; no gymnasium
wrappers, rl4d keeps time itself) built with:

* ``obs_mode="none"``: ManiSkill computes no observation; rl4d renders the cameras it needs itself
  (``envs/maniskill_cameras.py``) and reads ``agent_pos`` from the robot;
* ``control_mode="pd_joint_pos"``: absolute joint targets, the mode the motion planners emit; rl4d's actions in
  ``[-1, 1]`` map affinely onto the controller's bounds (joint limits; the gripper is already ``[-1, 1]``);
* CPU physics (``sim_backend="physx_cpu"``) by default; ``"physx_cuda"`` where CUDA exists. Rendering runs on
  the GPU when there is one, else on the CPU (Mesa's lavapipe Vulkan driver).

ManiSkill's own episode end (``terminated`` at success) is ignored: as in the MuJoCo suites an episode runs until
rl4d's ``max_episode_steps``, and ``success`` is reported at every step.

Errors a user can fix are :class:`envs.tasks.TaskUnavailableError` with one message each: ManiSkill not
installed, a task whose assets must be downloaded (checked before ManiSkill would prompt for the download, so it
never waits for an answer), and no Vulkan device.
"""

from __future__ import annotations

import importlib
import re
from typing import Any

import numpy as np
import torch

from envs.maniskill_tasks import GOAL_ACTORS
from envs.tasks import TaskSpec, TaskUnavailableError

SIM_BACKENDS = ("physx_cpu", "physx_cuda")
CONTROL_MODE = "pd_joint_pos"
_INSTALL_HINT = "run `bash scripts/install.sh` (it installs mani-skill==3.0.1 and sapien==3.0.3); see docs/maniskill.md"
_VULKAN_HINT = (
    "install a Vulkan driver: on a CPU machine Mesa >= 25's lavapipe (`bash scripts/install_vulkan.sh` as root; "
    "on Debian 12 it comes from bookworm-backports, Mesa 22's lavapipe is rejected), on a GPU machine the GPU "
    "vendor's Vulkan driver; see docs/maniskill.md"
)
_VULKAN_ERROR = re.compile(r"vk::|vulkan|rendering device|incompatibledriver|initializationfailed", re.IGNORECASE)


def import_maniskill() -> Any:
    """``mani_skill.envs`` (registers the ManiSkill tasks), or :class:`TaskUnavailableError` saying how to install."""
    try:
        return importlib.import_module("mani_skill.envs")
    except ImportError as err:
        raise TaskUnavailableError(f"ManiSkill is not installed ({err}); {_INSTALL_HINT}") from err


def missing_assets(env_id: str) -> list[str]:
    """The ManiSkill data-source ids that ``env_id`` needs and that are not on disk (``[]``: it can be built)."""
    import_maniskill()
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id not in REGISTERED_ENVS:
        raise TaskUnavailableError(f"mani-skill has no task {env_id!r} (is the installed version 3.0.1?)")
    missing = []
    for asset_id in REGISTERED_ENVS[env_id].asset_download_ids or []:
        ids = (assets.expand_data_group_into_individual_data_source_ids(asset_id)
               if asset_id in assets.DATA_GROUPS else [asset_id])
        missing += [i for i in ids if not assets.is_data_source_downloaded(i)]
    return sorted(set(missing))


def _render_backend() -> str:
    return "gpu" if torch.cuda.is_available() else "cpu"


class ManiSkillSim:
    """One ManiSkill env for an rl4d task.

    Args:
        task: its ``TaskSpec`` (suite ``"maniskill"``).
        image_size: ``(H, W)`` every sensor camera renders at (only cameras rl4d asks for are ever rendered).
        sim_backend: ``"physx_cpu"`` (default) or ``"physx_cuda"`` (needs CUDA).

    Attributes read by experts: ``gym_env`` (the unwrapped ManiSkill ``BaseEnv``), ``episode_index`` (incremented
    by the TorchRL env at each reset, first episode 0), ``episode_seed``, ``last_info`` (ManiSkill's info dict of
    the last reset or step). ``data`` is the ManiSkill scene (``experts.get_sim`` recognises a handle by it).
    """

    def __init__(self, task: TaskSpec, image_size: tuple[int, int] = (84, 84), sim_backend: str = "physx_cpu"):
        if sim_backend not in SIM_BACKENDS:
            raise ValueError(f"sim_backend must be one of {SIM_BACKENDS}, got {sim_backend!r}")
        if sim_backend == "physx_cuda" and not torch.cuda.is_available():
            raise TaskUnavailableError("sim_backend='physx_cuda' needs a CUDA device; none is visible here")
        import_maniskill()
        missing = missing_assets(task.env_id)
        if missing:
            raise TaskUnavailableError(
                f"ManiSkill task {task.env_id!r} needs assets that are not on disk ({', '.join(missing[:5])}); "
                f"fetch them with `python -m mani_skill.utils.download_asset {task.env_id}` (needs internet)"
            )
        import gymnasium as gym

        height, width = image_size
        try:
            env = gym.make(
                task.env_id,
                obs_mode="none",
                control_mode=CONTROL_MODE,
                sim_backend=sim_backend,
                render_backend=_render_backend(),
                sensor_configs={"width": int(width), "height": int(height)},
            )
        except RuntimeError as err:
            if _VULKAN_ERROR.search(str(err)):
                raise TaskUnavailableError(
                    f"ManiSkill (SAPIEN) found no usable Vulkan device ({err}); {_VULKAN_HINT}"
                ) from err
            raise
        self.task = task
        self.gym_env = env.unwrapped
        self._wrapped = env
        space = self.gym_env.single_action_space
        self.action_low = np.asarray(space.low, dtype=np.float64)
        self.action_high = np.asarray(space.high, dtype=np.float64)
        if self.action_low.shape != (task.action_dim,):
            raise RuntimeError(f"{task.env_id}: action space {space} does not match the registry's {task.action_dim}")
        self.episode_index = -1
        self.episode_seed: int | None = None
        self.last_info: dict = {}

    @property
    def data(self) -> Any:
        """The ManiSkill scene (``ManiSkillScene``)."""
        return self.gym_env.scene

    # ------------------------------------------------------------------ actions
    def to_env_action(self, action: np.ndarray) -> np.ndarray:
        """rl4d action ``[A]`` in ``[-1, 1]`` -> the controller's units (joint targets, gripper command)."""
        return self.action_low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (self.action_high - self.action_low)

    def from_env_action(self, action: np.ndarray) -> np.ndarray:
        """Controller units -> rl4d's ``[-1, 1]`` (inverse of :meth:`to_env_action`, clipped)."""
        scaled = 2.0 * (np.asarray(action, dtype=np.float64) - self.action_low) / (self.action_high - self.action_low)
        return np.clip(scaled - 1.0, -1.0, 1.0)

    # ------------------------------------------------------------------ episode
    def reset(self, episode_seed: int) -> None:
        """Reset to the initial state ManiSkill draws from ``episode_seed`` (tasks that reconfigure rebuild here)."""
        _, self.last_info = self.gym_env.reset(seed=int(episode_seed))

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        """Apply one rl4d action; return ``(reward, success, terminated)`` (``terminated`` is always False)."""
        env_action = torch.as_tensor(self.to_env_action(action), dtype=torch.float32)
        _, reward, _, _, info = self.gym_env.step(env_action)
        self.last_info = info
        return float(reward.reshape(-1)[0]), self.success(), False

    def success(self) -> bool:
        flag = self.last_info.get("success")
        return bool(flag.reshape(-1)[0]) if flag is not None else False

    def agent_pos(self) -> np.ndarray:
        """Robot joint positions, then the goal's world position where the cloud cannot show it
        (``GOAL_ACTORS``), float32 ``[S]`` (see ``TaskSpec.agent_pos_doc``)."""
        qpos = self.gym_env.agent.robot.get_qpos()[0]
        goal = GOAL_ACTORS.get(self.task.env_id)
        if goal is not None:
            qpos = torch.cat([qpos, getattr(self.gym_env, goal).pose.p[0].to(qpos)])
        return qpos.cpu().numpy().astype(np.float32)

    def close(self) -> None:
        self._wrapped.close()
