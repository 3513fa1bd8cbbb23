"""rl4d environments: task registry, TorchRL envs for Adroit and MetaWorld, cameras, point-cloud transforms.

    from envs import make_env, list_tasks, get_task, CameraSpec
    env = make_env("adroit/door", image_size=(84, 84), num_points=512)
    td = env.rollout(10)

See docs/envs.md. The names above load on first use (PEP 562), so a light submodule (``import envs.cameras``,
``import envs.window_sampler``) does not import MuJoCo, the simulators or TorchRL.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

from common.lazy_exports import lazy_exports

_EXPORTS = {
    "CameraSpec": "envs.cameras",
    "get_sim": "envs.factory",
    "make_env": "envs.factory",
    "TaskSpec": "envs.tasks",
    "get_task": "envs.tasks",
    "list_tasks": "envs.tasks",
}

__all__ = ["CameraSpec", "TaskSpec", "get_sim", "get_task", "list_tasks", "make_env"]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
