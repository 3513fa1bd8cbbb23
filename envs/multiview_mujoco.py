"""Multi-view renders of a MuJoCo env's current state (Adroit, MetaWorld) for DiffuView pretraining data.

The MuJoCo hook of ``envs/multiview_renderer.py``: one picture is ``MujocoRGBDRenderer`` with ``make_env``'s
settings and the task's default scene camera with its GL pose overridden (the path ``make_env`` takes for
``CameraSpec(name=default, pose=P)``), so a view at the default pose is ``make_env``'s observation bit for bit and
shading matches too (tested in ``tests/test_multiview_data.py``).
"""

from __future__ import annotations

import numpy as np

from envs.cameras import CameraSpec, resolve_pose
from envs.multiview_renderer import MultiViewRendererBase

__all__ = ["MultiViewRenderer"]


class MultiViewRenderer(MultiViewRendererBase):
    """Renders any camera poses of a MuJoCo env's *current* simulator state, exactly as ``make_env`` would.

    Args:
        env: an env built by ``envs.make_env`` (it may render nothing itself: ``observations=("agent_pos",)``).
        image_size: ``(H, W)``.
        fovy: field of view override in degrees (``None`` = the default camera's).
    """

    def __init__(self, env, image_size: tuple[int, int], fovy: float | None = None) -> None:
        from envs.mujoco_renderer import MujocoRGBDRenderer

        super().__init__(env, image_size)
        self.renderer = MujocoRGBDRenderer(self.sim.model, *self.image_size)
        self.cam_id = self.renderer.named_camera_id(self.task.default_camera)
        self.fovy = float(fovy) if fovy is not None else float(self.sim.model.cam_fovy[self.cam_id])
        self.intrinsics = self.renderer.intrinsics(self.fovy)

    def default_pose(self) -> np.ndarray:
        """The default camera's camera-to-world pose in the current state (upright, as ``make_env`` renders it)."""
        base = self.renderer.camera_pose(self.sim.data, self.cam_id)
        return resolve_pose(CameraSpec(name=self.task.default_camera), base, self.task.workspace_center)

    def render_view(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.renderer.update_scene(self.sim.data, self.cam_id, pose, self.fovy)
        return self.renderer.render_current()

    def close(self) -> None:
        self.renderer.close()
