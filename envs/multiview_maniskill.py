"""Multi-view renders of a ManiSkill env's current state for DiffuView pretraining data (``envs/multiview_data.py``).

The ManiSkill hook of ``envs/multiview_renderer.py`` (the MuJoCo one: ``envs/multiview_mujoco.py``). It renders
exactly the way ``make_env`` renders a ManiSkill camera (``envs/maniskill_cameras.py``): the task's default sensor
camera (``base_camera``, unmounted) is moved to each pose with ``set_local_pose`` and takes one picture, so V views
of one state cost V pictures and no re-simulation, and a view at the default pose is ``make_env``'s observation of
that state (tested). The sensor renders at the size it was built with (``make_env(..., image_size=...)``), so the
env must be built at the dataset's image size; it belongs to the env (closed with it, not by ``close()``).

Depth is ManiSkill's ``minimal`` shader's: metric z-depth with a 1 mm resolution (int16 millimetres), 0 where no
geometry was hit (ManiSkill's scene has a floor but no walls: views above the horizon see empty sky).
"""

from __future__ import annotations

import numpy as np

from envs.cameras import CameraSpec, resolve_pose
from envs.multiview_renderer import MultiViewRendererBase

__all__ = ["ManiSkillMultiViewRenderer"]

_POSE_ATOL = 1e-4  # a pose read back from the renderer vs the one asked for (quaternion round trip, float32)


class ManiSkillMultiViewRenderer(MultiViewRendererBase):
    """Renders any OpenCV camera-to-world poses of a ManiSkill env's *current* state through its default sensor.

    Args:
        env: an env built by ``envs.make_env`` for a ``maniskill/...`` task at ``image_size`` (it may render
            nothing itself: ``observations=("agent_pos",)``).
        image_size: ``(H, W)``; must be the size the env's sensors were built at.
        fovy: vertical field of view in degrees (``None`` = the default camera's).
    """

    def __init__(self, env, image_size: tuple[int, int], fovy: float | None = None) -> None:
        super().__init__(env, image_size)
        self.cameras = env.base_env.renderer  # the env's ManiSkillCameras: the one rendering path
        self.camera_name = self.task.default_camera
        if self.cameras.is_mounted(self.camera_name):
            raise ValueError(f"{self.task.name}'s default camera {self.camera_name!r} rides on the robot: it "
                             "cannot be moved to random poses")
        config = self.sim.gym_env._sensor_configs[self.camera_name]
        built = (int(config.height), int(config.width))
        if built != self.image_size:
            raise ValueError(f"{self.task.name}: the env's cameras render {built}, not the asked-for "
                             f"{self.image_size}; build it with make_env(..., image_size={self.image_size})")
        self.fovy = float(fovy) if fovy is not None else self.cameras.fovy_deg(self.camera_name)
        self._intrinsics: np.ndarray | None = None

    @property
    def intrinsics(self) -> np.ndarray:
        """``K [3, 3]`` float32 at ``fovy``, as the sensor reports it (read from one picture at the default pose, the
        first time it is asked for: the sensor sets its field of view and K where it renders)."""
        if self._intrinsics is None:
            _, _, self._intrinsics, _ = self.cameras.render(self.camera_name, self.default_pose(), self.fovy)
        return self._intrinsics

    def default_pose(self) -> np.ndarray:
        """The default camera's camera-to-world pose (OpenCV, upright), as ``make_env`` renders it."""
        spec = CameraSpec(name=self.camera_name)
        return resolve_pose(spec, self.cameras.config_pose(self.camera_name), self.task.workspace_center)

    def render_view(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One picture; raises ``RuntimeError`` if the sensor rendered another pose or field of view."""
        rgb, depth, k, rendered = self.cameras.render(self.camera_name, pose, self.fovy)
        if self._intrinsics is None:
            self._intrinsics = k
        if not (np.allclose(rendered, pose, atol=_POSE_ATOL) and np.allclose(k, self._intrinsics)):
            raise RuntimeError(f"{self.task.name}: the sensor rendered another pose or field of view than "
                               f"asked for (pose off by {np.abs(rendered - pose).max():.2e})")
        return rgb, depth
