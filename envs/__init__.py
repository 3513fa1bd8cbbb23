"""rl4d environments: task registry, TorchRL envs for Adroit and MetaWorld, cameras, point-cloud transforms.

    from envs import make_env, list_tasks, get_task, CameraSpec
    env = make_env("adroit/door", image_size=(84, 84), num_points=512)
    td = env.rollout(10)

See docs/envs.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from envs.cameras import CameraSpec  # noqa: E402
from envs.factory import get_sim, make_env  # noqa: E402
from envs.tasks import TaskSpec, get_task, list_tasks  # noqa: E402

__all__ = ["CameraSpec", "TaskSpec", "get_sim", "get_task", "list_tasks", "make_env"]
