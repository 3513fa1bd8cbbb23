"""The TorchRL env of every MuJoCo task (Adroit, MetaWorld): steps a ``MujocoSim`` and renders RGB-D views.

``MujocoTaskEnv`` is a :class:`envs.task_env.TaskEnv` (keys, specs and seeding are documented there and in
docs/CONVENTIONS.md); this file adds what is MuJoCo's: named scene cameras or free cameras, posed and rendered by
``envs.mujoco_renderer.MujocoRGBDRenderer`` (one-pass RGB-D), and ``point_cloud`` (when built with a
``FusedPointCloud``: the fast path ``make_env`` uses; values identical to the ``envs/transforms`` chain).

Suite specifics (how to reset, step, read proprioception and success) live in a ``MujocoSim`` subclass
(``envs/adroit.py``, ``envs/metaworld.py``). Experts read privileged state through ``env.sim``
(``.model``, ``.data``, ``.gym_env``, ``.episode_index``, ``.episode_seed``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs.cameras import CameraSpec, default_free_pose, resolve_pose
from envs.mujoco_renderer import MujocoRGBDRenderer
from envs.task_env import TaskEnv, View


class MujocoSim:
    """Handle on one simulator instance; suites subclass it.

    Attributes read by experts: ``model`` / ``data`` (mujoco), ``gym_env`` (the unwrapped gymnasium env),
    ``episode_index`` (incremented at each reset, first episode is 0) and ``episode_seed``.
    """

    def __init__(self, gym_env) -> None:
        self.gym_env = gym_env
        self.episode_index = -1
        self.episode_seed: int | None = None

    @property
    def model(self):
        return self.gym_env.model

    @property
    def data(self):
        return self.gym_env.data

    def reset(self, episode_seed: int) -> None:
        """Reset the simulator to the initial state drawn from ``episode_seed``."""
        raise NotImplementedError

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        """Apply one action; return ``(reward, success, terminated)``."""
        raise NotImplementedError

    def agent_pos(self) -> np.ndarray:
        """Robot proprioception, float32 ``[S]``."""
        raise NotImplementedError

    def close(self) -> None:
        self.gym_env.close()


class MujocoTaskEnv(TaskEnv):
    """``TaskEnv`` over a ``MujocoSim`` (arguments: see ``TaskEnv``); ``CameraSpec.name`` names a scene camera,
    ``None`` is a free camera (its ``pose``, or a default pose looking at the workspace)."""

    # ------------------------------------------------------------------ cameras
    def _open_cameras(self) -> None:
        self.renderer = MujocoRGBDRenderer(self.sim.model, *self.image_size) if self._renders else None
        self._cam_ids = [self._camera_id(spec) for spec in self._cameras]
        if self._renders:  # fail now, not at the first reset, for a camera that can't be honoured
            mujoco.mj_forward(self.sim.model, self.sim.data)  # camera poses of the initial state
            self._view_poses()

    def _camera_id(self, spec: CameraSpec) -> int | None:
        if spec.name is None:
            return None
        model = self.sim.model
        names = [model.camera(i).name for i in range(model.ncam)]
        if spec.name not in names:
            raise KeyError(f"unknown camera {spec.name!r} for {self.task.name}; cameras in this scene: {names}")
        return names.index(spec.name)

    def _fovy(self, spec: CameraSpec, cam_id: int | None) -> float:
        if spec.fovy is not None:
            return float(spec.fovy)
        if cam_id is not None:
            return float(self.sim.model.cam_fovy[cam_id])
        return float(self.sim.model.vis.global_.fovy)

    def _base_pose(self, spec: CameraSpec, cam_id: int | None) -> np.ndarray:
        if spec.pose is not None:
            return spec.pose
        if cam_id is None:
            lo, hi = self.task.workspace_box
            return default_free_pose(self.task.workspace_center, 1.5 * float(np.linalg.norm(hi - lo)))
        return self.renderer.camera_pose(self.sim.data, cam_id)

    def _view_poses(self, cameras: list[CameraSpec] | None = None) -> list[np.ndarray]:
        cameras = self._cameras if cameras is None else cameras
        center = self.task.workspace_center
        return [resolve_pose(s, self._base_pose(s, i), center) for s, i in zip(cameras, self._cam_ids)]

    def _check_shift(self, cameras: list[CameraSpec], index: int) -> None:
        if self._renders:
            self._view_poses(cameras)  # raises ValueError for an impossible pose (checked in the current state)

    # ------------------------------------------------------------------ rendering
    def _render_views(self) -> list[View]:
        views = []
        for spec, cam_id, pose in zip(self._cameras, self._cam_ids, self._view_poses()):
            fovy = self._fovy(spec, cam_id)
            self.renderer.update_scene(self.sim.data, cam_id, pose, fovy)
            rgb, depth = self.renderer.render_current()
            views.append((rgb, depth, self.renderer.intrinsics(fovy), np.asarray(pose, dtype=np.float32)))
        return views
