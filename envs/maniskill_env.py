"""The TorchRL env for ManiSkill3 tasks: the same keys, specs and camera conventions as the MuJoCo suites.

``ManiSkillTaskEnv`` is a :class:`envs.task_env.TaskEnv` over a :class:`envs.maniskill_sim.ManiSkillSim`: it
writes per step exactly what the MuJoCo suites write (docs/CONVENTIONS.md; keys, specs, seeding and the clock are
``TaskEnv``'s), with the world-frame ``point_cloud`` from the same back-projection, crop and FPS code. Only the
keys asked for are written, and only the cameras of asked-for image keys are rendered
(``envs/maniskill_cameras.py``).

Cameras: ``CameraSpec(name)`` names a sensor camera of the task (``base_camera``; ``hand_camera`` on the tasks
whose robot is ``panda_wristcam``); ``name=None`` is a free camera (its ``pose`` or a default pose in front of
the workspace) rendered through the task's default sensor. ``set_camera_shift`` moves a view on its orbit from the
next reset on, as on MuJoCo (mounted cameras cannot be shifted).

Seeding: as on MuJoCo, ``set_seed(s)`` seeds the generator that draws one episode seed per reset, passed to
ManiSkill's ``reset(seed=...)``; ``set_next_episode_seed(e)`` forces the next one.
"""

from __future__ import annotations

import numpy as np

from envs.cameras import CameraSpec, default_free_pose, resolve_pose
from envs.maniskill_cameras import ManiSkillCameras
from envs.task_env import TaskEnv, View


class ManiSkillTaskEnv(TaskEnv):
    """``TaskEnv`` over a ``ManiSkillSim`` with RGB-D views of its sensor cameras.

    Args: as ``TaskEnv`` (``task``, ``sim``, ``cameras``, ``image_size``, ``observations``, ``seed``,
    ``max_episode_steps``, ``device``, ``point_cloud``); ``image_size`` must be the size the sim's cameras were
    built at.
    """

    # ------------------------------------------------------------------ cameras
    def _open_cameras(self) -> None:
        self.renderer = ManiSkillCameras(self.sim.gym_env)
        for spec in self._cameras:
            self._check_camera(spec)
        if self._renders:
            self._view_poses()  # fail now for a shift that can't be honoured

    def _sensor_name(self, spec: CameraSpec) -> str:
        return spec.name if spec.name is not None else self.task.default_camera

    def _check_camera(self, spec: CameraSpec) -> None:
        name = self._sensor_name(spec)
        if name not in self.renderer.names():
            raise KeyError(f"unknown camera {name!r} for {self.task.name}; cameras in this task: {self.renderer.names()}")
        if self.renderer.is_mounted(name) and (spec.has_shift or spec.pose is not None or spec.name is None):
            raise ValueError(f"camera {name!r} of {self.task.name} rides on the robot: it cannot be moved or shifted")

    def _fovy(self, spec: CameraSpec) -> float:
        return float(spec.fovy) if spec.fovy is not None else self.renderer.fovy_deg(self._sensor_name(spec))

    def _view_pose(self, spec: CameraSpec) -> np.ndarray | None:
        """The OpenCV camera-to-world pose to render ``spec`` at; ``None`` for a mounted camera (rendered in place)."""
        name = self._sensor_name(spec)
        if self.renderer.is_mounted(name):
            return None
        if spec.pose is not None:
            base = spec.pose
        elif spec.name is None:
            lo, hi = self.task.workspace_box
            base = default_free_pose(self.task.workspace_center, 1.5 * float(np.linalg.norm(hi - lo)))
        else:
            base = self.renderer.config_pose(name)
        return resolve_pose(spec, base, self.task.workspace_center)

    def _view_poses(self, cameras: list[CameraSpec] | None = None) -> list[np.ndarray | None]:
        return [self._view_pose(s) for s in (self._cameras if cameras is None else cameras)]

    def _check_shift(self, cameras: list[CameraSpec], index: int) -> None:
        """Also refuses to shift a camera mounted on the robot."""
        self._check_camera(cameras[index])
        self._view_pose(cameras[index])  # raises ValueError for an impossible pose

    # ------------------------------------------------------------------ rendering
    def _render_views(self) -> list[View]:
        return [self.renderer.render(self._sensor_name(s), p, self._fovy(s))
                for s, p in zip(self._cameras, self._view_poses())]
