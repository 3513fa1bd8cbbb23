"""rl4d environments: task registry, TorchRL envs for Adroit and MetaWorld, cameras, point-cloud transforms.

    from envs import make_env, list_tasks, get_task, CameraSpec
    env = make_env("adroit/door", image_size=(84, 84), num_points=512)
    td = env.rollout(10)

See docs/envs.md. The names above load on first use (PEP 562), so ``import envs.camera_geometry`` (pure torch and
numpy camera maths, which the renderer needs) does not import MuJoCo, the simulators or TorchRL.
"""

from __future__ import annotations

import importlib
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco

_EXPORTS = {
    "CameraSpec": "envs.cameras",
    "get_sim": "envs.factory",
    "make_env": "envs.factory",
    "TaskSpec": "envs.tasks",
    "get_task": "envs.tasks",
    "list_tasks": "envs.tasks",
}

__all__ = ["CameraSpec", "TaskSpec", "get_sim", "get_task", "list_tasks", "make_env"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
