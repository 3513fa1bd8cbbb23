"""One render loop for DiffuView's multi-view pretraining data, whatever the simulator.

A multi-view renderer turns camera poses into RGB-D pictures of an env's *current* simulator state (one state, V
pictures, no re-simulation per view). What differs between simulators is how one picture at one pose is taken:
that is the hook :meth:`MultiViewRendererBase.render_view` (MuJoCo: ``envs/multiview_mujoco.py``; ManiSkill:
``envs/multiview_maniskill.py``). The loop over poses, the output arrays and the argument checks live here once.
:func:`make_multiview_renderer` picks the suite's renderer.
"""

from __future__ import annotations

import abc

import numpy as np

__all__ = ["MultiViewRendererBase", "make_multiview_renderer"]


class MultiViewRendererBase(abc.ABC):
    """Renders any OpenCV camera-to-world poses of an env's current state, exactly as ``make_env`` would.

    A subclass sets ``fovy`` (degrees) and offers ``intrinsics`` (``K [3, 3]`` float32 at ``fovy``; an attribute or
    a property), :meth:`default_pose`, :meth:`render_view` and, where it owns something, :meth:`close`.

    Args:
        env: an env built by ``envs.make_env`` (it may render nothing itself: ``observations=("agent_pos",)``).
        image_size: ``(H, W)`` of every picture.
    """

    intrinsics: np.ndarray
    fovy: float

    def __init__(self, env, image_size: tuple[int, int]) -> None:
        from envs.factory import get_sim

        if len(image_size) != 2 or min(int(s) for s in image_size) <= 0:
            raise ValueError(f"image_size must be (H, W) with positive sizes, got {image_size}")
        self.sim = get_sim(env)
        self.task = env.task
        self.image_size = (int(image_size[0]), int(image_size[1]))

    @abc.abstractmethod
    def default_pose(self) -> np.ndarray:
        """The task's default camera's camera-to-world pose ``[4, 4]`` (OpenCV, upright), as ``make_env`` renders
        it."""

    @abc.abstractmethod
    def render_view(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``pose [4, 4]`` float32 -> ``(rgb [H, W, 3] uint8, depth [H, W] float32 metres)`` of the current state."""

    def render(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``poses [V, 4, 4]`` -> ``(rgb [V, H, W, 3] uint8, depth [V, H, W] float32 metres)`` of the current state."""
        poses = np.asarray(poses, dtype=np.float32).reshape(-1, 4, 4)
        h, w = self.image_size
        rgb = np.empty((len(poses), h, w, 3), dtype=np.uint8)
        depth = np.empty((len(poses), h, w), dtype=np.float32)
        for v, pose in enumerate(poses):
            rgb[v], depth[v] = self.render_view(pose)
        return rgb, depth

    def close(self) -> None:
        """Frees what the renderer owns (nothing by default)."""


def make_multiview_renderer(env, image_size: tuple[int, int], fovy: float | None = None) -> MultiViewRendererBase:
    """The renderer of ``env``'s suite: ``envs.multiview_mujoco.MultiViewRenderer`` (MuJoCo suites) or
    ``envs.multiview_maniskill.ManiSkillMultiViewRenderer``, at field of view ``fovy`` degrees (``None`` = the
    default camera's)."""
    if env.task.suite == "maniskill":
        from envs.multiview_maniskill import ManiSkillMultiViewRenderer  # imports SAPIEN only here

        return ManiSkillMultiViewRenderer(env, image_size, fovy=fovy)
    from envs.multiview_mujoco import MultiViewRenderer

    return MultiViewRenderer(env, image_size, fovy=fovy)
