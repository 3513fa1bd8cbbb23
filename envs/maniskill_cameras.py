"""RGB-D views of a ManiSkill scene through its own sensor cameras, in rl4d's camera convention.

Why not ManiSkill's ``rgbd`` / ``pointcloud`` observation modes: they render every sensor of the task at every step
(and build a dense cloud), slow on a CPU Vulkan driver. Here only the views rl4d asks for are rendered, each by one
of the task's sensor cameras (created by ManiSkill at the size asked for through ``sensor_configs``):

* an unmounted camera (``base_camera``) is moved to the view's pose with ``set_local_pose`` before its picture, so
  one sensor renders any number of views (view shifts, several poses of one camera, free cameras);
* a mounted camera (``hand_camera`` on the wrist) renders where the robot carries it; it cannot be shifted.

Per view: ``Color`` (uint8 RGB) and ``PositionSegmentation`` (camera-frame position in millimetres, int16: ManiSkill's
``minimal`` shader) are read back; metric z-depth is ``-z / 1000`` (0 where nothing was hit), the intrinsics are
SAPIEN's (principal point at the image centre, pixel centres at +0.5: the camera-frame positions back-project onto
exactly these rays, within the 1 mm quantisation; tested), and the camera-to-world matrix is SAPIEN's model matrix
turned from the OpenGL camera frame (x right, y up, z backwards) into OpenCV's (x right, y down, z forward).

SAPIEN poses a camera in its own body frame (x forward, y left, z up); OpenCV's axes in that frame are
``x_cv = -y``, ``y_cv = -z``, ``z_cv = x``, which is what :data:`CV_TO_SAPIEN` converts.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: ``R_sapien = R_opencv @ CV_TO_SAPIEN``: the SAPIEN camera body axes (forward, left, up) in OpenCV camera axes.
CV_TO_SAPIEN = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def sapien_pose_matrix(pose_cv: np.ndarray) -> np.ndarray:
    """4x4 SAPIEN camera pose (body frame x forward, y left, z up) of an OpenCV camera-to-world matrix."""
    out = np.array(pose_cv, dtype=np.float64)
    out[:3, :3] = out[:3, :3] @ CV_TO_SAPIEN
    return out


class ManiSkillCameras:
    """Renders views of the ManiSkill env ``gym_env`` (unwrapped ``BaseEnv``) through its sensor cameras."""

    def __init__(self, gym_env: Any) -> None:
        self.gym_env = gym_env

    # Sensors are looked up at each call: tasks that reconfigure at reset (PegInsertionSide) rebuild them.
    def _sensor(self, name: str) -> Any:
        sensors = self.gym_env._sensors
        if name not in sensors:
            raise KeyError(f"unknown camera {name!r}; this ManiSkill task's cameras: {list(sensors)}")
        return sensors[name]

    def names(self) -> list[str]:
        return list(self.gym_env._sensors)

    def is_mounted(self, name: str) -> bool:
        return self._sensor(name).camera.mount is not None

    def config_pose(self, name: str) -> np.ndarray:
        """Camera-to-world 4x4 (OpenCV) of an unmounted sensor as the task defines it (float32)."""
        config = self.gym_env._sensor_configs[name]
        sapien_pose = config.pose.sp.to_transformation_matrix()
        cv = np.array(sapien_pose, dtype=np.float64)
        cv[:3, :3] = cv[:3, :3] @ CV_TO_SAPIEN.T
        return cv.astype(np.float32)

    def current_pose(self, name: str) -> np.ndarray:
        """Camera-to-world 4x4 (OpenCV) of the sensor now (for a mounted one: where the robot holds it)."""
        self.gym_env.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        return self._pose(self._sensor(name).camera)

    def fovy_deg(self, name: str) -> float:
        return math.degrees(float(self.gym_env._sensor_configs[name].fov))

    @staticmethod
    def _pose(camera: Any) -> np.ndarray:
        return (camera.get_model_matrix()[0].cpu().double().numpy() @ GL_TO_CV).astype(np.float32)

    def render(
        self, name: str, pose_cv: np.ndarray | None, fovy_deg: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One view: ``(rgb [H, W, 3] uint8, depth [H, W] float32 m, K [3, 3] float32, pose [4, 4] float32)``.

        ``pose_cv`` (OpenCV camera-to-world) moves an unmounted camera there first; ``None`` renders it where it is
        (mounted cameras). The returned pose is read back from the renderer: the pose really rendered.
        """
        camera = self._sensor(name).camera
        if pose_cv is not None:
            if camera.mount is not None:
                raise ValueError(f"camera {name!r} is mounted on the robot: it cannot be moved to another pose")
            import sapien

            camera.set_local_pose(sapien.Pose(sapien_pose_matrix(pose_cv).astype(np.float32)))
        if abs(math.degrees(camera.fovy) - fovy_deg) > 1e-6:
            camera.set_fovy(math.radians(fovy_deg), compute_x=True)
            camera._cached_intrinsic_matrix = None  # ManiSkill caches K; it changes with the field of view
        self.gym_env.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        camera.take_picture()
        color, position = camera.get_picture(["Color", "PositionSegmentation"])
        rgb = color[0, ..., :3].cpu().numpy()
        depth = (-position[0, ..., 2].cpu().numpy().astype(np.float32)) / np.float32(1000.0)
        k = camera.get_intrinsic_matrix()[0].cpu().numpy().astype(np.float32)
        return np.ascontiguousarray(rgb), np.maximum(depth, 0.0), k, self._pose(camera)
