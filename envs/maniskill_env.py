"""The TorchRL env for ManiSkill3 tasks: the same keys, specs and camera conventions as the MuJoCo suites.

``ManiSkillTaskEnv`` is an ``EnvBase`` (batch size ``()``) over a :class:`envs.maniskill_sim.ManiSkillSim` that
writes per step exactly what ``envs.mujoco_task_env.MujocoTaskEnv`` writes (docs/CONVENTIONS.md): ``agent_pos``
``[S]``, ``episode_progress`` ``[1]``, ``pixels`` ``[(V,) H, W, 3]`` uint8, ``depth`` ``[(V,) H, W]`` float32 metres
(0 = invalid), ``intrinsics`` ``[(V,) 3, 3]``, ``extrinsics`` ``[(V,) 4, 4]`` (camera-to-world, OpenCV),
``success`` bool ``[1]``, ``reward`` ``[1]``, ``done``/``terminated``/``truncated``, and with a ``FusedPointCloud``
the world-frame ``point_cloud`` ``[N, C]`` (the same back-projection, crop and FPS code as MuJoCo's). Only the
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

import dataclasses

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.cameras import CameraSpec, default_free_pose, resolve_pose
from envs.maniskill_cameras import ManiSkillCameras
from envs.maniskill_sim import ManiSkillSim
from envs.mujoco_task_env import PROGRESS_KEY, RENDER_KEYS
from envs.tasks import TaskSpec
from envs.transforms.fused import FusedPointCloud


class ManiSkillTaskEnv(EnvBase):
    """TorchRL env over a ``ManiSkillSim`` with RGB-D views of its sensor cameras.

    Args: as ``MujocoTaskEnv`` (``task``, ``sim``, ``cameras``, ``image_size``, ``observations``, ``seed``,
    ``max_episode_steps``, ``device``, ``point_cloud``); ``image_size`` must be the size the sim's cameras were
    built at.
    """

    def __init__(
        self,
        task: TaskSpec,
        sim: ManiSkillSim,
        cameras: list[CameraSpec],
        image_size: tuple[int, int] = (84, 84),
        observations=("agent_pos",) + RENDER_KEYS,
        seed: int | None = None,
        max_episode_steps: int | None = None,
        device="cpu",
        point_cloud: FusedPointCloud | None = None,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        if len(image_size) != 2 or min(image_size) <= 0:
            raise ValueError(f"image_size must be (H, W) with positive sizes, got {image_size}")
        valid = ("agent_pos", PROGRESS_KEY) + RENDER_KEYS + (("point_cloud",) if point_cloud is not None else ())
        bad = [k for k in observations if k not in valid]
        if bad:
            raise ValueError(f"unknown observation keys {bad}; the base env writes {list(valid)}")
        self.task = task
        self.instruction = task.instruction
        self.sim = sim
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.obs_keys = tuple(observations)
        self.max_episode_steps = int(max_episode_steps or task.max_episode_steps)
        if self.max_episode_steps <= 0:
            raise ValueError(f"max_episode_steps must be positive, got {max_episode_steps}")
        self.point_cloud = point_cloud if "point_cloud" in self.obs_keys else None
        self._renders = any(k in RENDER_KEYS for k in self.obs_keys) or self.point_cloud is not None
        self._cpu = self.device is None or self.device == torch.device("cpu")
        self.renderer = ManiSkillCameras(sim.gym_env)
        self._cameras = list(cameras)
        for spec in self._cameras:
            self._check_camera(spec)
        self._pending_cameras: list[CameraSpec] | None = None
        self._step_count = 0
        self._next_episode_seed: int | None = None
        self._make_specs()
        self._set_seed(seed)
        if self._renders:
            self._view_poses()  # fail now for a shift that can't be honoured

    # ------------------------------------------------------------------ cameras
    @property
    def num_views(self) -> int:
        return len(self._cameras)

    @property
    def cameras(self) -> list[CameraSpec]:
        """The camera specs in use (shift changes appear here after the next reset)."""
        return [dataclasses.replace(c) for c in self._cameras]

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

    def set_camera_shift(
        self,
        azimuth_deg: float | None = None,
        elevation_deg: float | None = None,
        distance_scale: float | None = None,
        camera_index: int = 0,
        orbit_center=None,
    ) -> CameraSpec:
        """Move view ``camera_index`` on its orbit (absolute values), from the next reset on; as on MuJoCo.

        ``ValueError`` for a shift that can't be honoured (or a camera mounted on the robot), ``IndexError`` for a
        camera index out of range. Returns the new ``CameraSpec``.
        """
        cameras = self._pending_cameras or self._cameras
        if not 0 <= camera_index < len(cameras):
            raise IndexError(f"camera_index {camera_index} out of range for {len(cameras)} camera(s)")
        changes = {
            k: v
            for k, v in {
                "azimuth_deg": azimuth_deg, "elevation_deg": elevation_deg, "distance_scale": distance_scale,
                "orbit_center": orbit_center,
            }.items()
            if v is not None
        }
        new = list(cameras)
        new[camera_index] = dataclasses.replace(cameras[camera_index], **changes)
        self._check_camera(new[camera_index])
        self._view_pose(new[camera_index])  # raises ValueError for an impossible pose
        self._pending_cameras = new
        return new[camera_index]

    # ------------------------------------------------------------------ specs
    def _stack(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        return shape if self.num_views == 1 else (self.num_views, *shape)

    def _make_specs(self) -> None:
        h, w = self.image_size
        task, dev = self.task, self.device
        obs = {"success": Categorical(2, shape=(1,), dtype=torch.bool, device=dev)}
        if "agent_pos" in self.obs_keys:
            obs["agent_pos"] = Unbounded(shape=(task.agent_pos_dim,), dtype=torch.float32, device=dev)
        if PROGRESS_KEY in self.obs_keys:
            obs[PROGRESS_KEY] = Bounded(0.0, 1.0, shape=(1,), dtype=torch.float32, device=dev)
        if "pixels" in self.obs_keys:
            obs["pixels"] = Bounded(0, 255, shape=self._stack((h, w, 3)), dtype=torch.uint8, device=dev)
        if "depth" in self.obs_keys:
            obs["depth"] = Bounded(0.0, 1e4, shape=self._stack((h, w)), dtype=torch.float32, device=dev)
        if "intrinsics" in self.obs_keys:
            obs["intrinsics"] = Unbounded(shape=self._stack((3, 3)), dtype=torch.float32, device=dev)
        if "extrinsics" in self.obs_keys:
            obs["extrinsics"] = Unbounded(shape=self._stack((4, 4)), dtype=torch.float32, device=dev)
        if self.point_cloud is not None:
            obs["point_cloud"] = Unbounded(
                shape=(self.point_cloud.num_points, self.point_cloud.channels), dtype=torch.float32, device=dev
            )
        self.observation_spec = Composite(obs, shape=())
        self.action_spec = Bounded(-1.0, 1.0, shape=(task.action_dim,), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=dev)
        done = Categorical(2, shape=(1,), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=done, terminated=done.clone(), truncated=done.clone(), shape=())

    # ------------------------------------------------------------------ observations
    def _observation(self, success: bool) -> dict[str, torch.Tensor]:
        out = {"success": torch.tensor([success], dtype=torch.bool)}
        if "agent_pos" in self.obs_keys:
            out["agent_pos"] = torch.from_numpy(self.sim.agent_pos())
        if PROGRESS_KEY in self.obs_keys:
            out[PROGRESS_KEY] = torch.tensor([self._step_count / self.max_episode_steps], dtype=torch.float32)
        if not self._renders:
            return out
        views = [self.renderer.render(self._sensor_name(s), p, self._fovy(s))
                 for s, p in zip(self._cameras, self._view_poses())]

        def stack(index: int) -> torch.Tensor:
            arrays = [v[index] for v in views]
            t = torch.from_numpy(arrays[0] if len(arrays) == 1 else np.stack(arrays))
            return t if self._cpu else t.to(self.device)

        rendered = dict(zip(RENDER_KEYS, (stack(i) for i in range(4))))
        if self.point_cloud is not None:
            out["point_cloud"] = self.point_cloud(
                rendered["depth"], rendered["intrinsics"], rendered["extrinsics"],
                rendered["pixels"] if self.point_cloud.rgb else None,
            )
        for key in RENDER_KEYS:
            if key in self.obs_keys:
                out[key] = rendered[key]
        return out

    def _to_td(self, entries: dict[str, torch.Tensor]) -> TensorDict:
        td = TensorDict(entries, batch_size=())
        return td if self._cpu else td.to(self.device)

    # ------------------------------------------------------------------ EnvBase API
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self._pending_cameras is not None:
            self._cameras, self._pending_cameras = self._pending_cameras, None
        if self._next_episode_seed is not None:
            episode_seed, self._next_episode_seed = self._next_episode_seed, None
        else:
            episode_seed = int(self._rng.integers(0, 2**31 - 1))
        self.sim.reset(episode_seed)
        self.sim.episode_seed = episode_seed
        self.sim.episode_index += 1
        self._step_count = 0
        obs = self._observation(success=False)
        false = torch.zeros(1, dtype=torch.bool)
        obs.update(done=false, terminated=false.clone(), truncated=false.clone())
        return self._to_td(obs)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        reward, success, terminated = self.sim.step(np.clip(action, -1.0, 1.0))
        self._step_count += 1
        truncated = self._step_count >= self.max_episode_steps
        obs = self._observation(success=bool(success))
        obs.update(
            reward=torch.tensor([reward], dtype=torch.float32),
            done=torch.tensor([bool(terminated) or truncated]),
            terminated=torch.tensor([bool(terminated)]),
            truncated=torch.tensor([truncated]),
        )
        return self._to_td(obs)

    def _set_seed(self, seed: int | None) -> int | None:
        self._rng = np.random.default_rng(seed)
        self._next_episode_seed = None
        return seed

    def set_next_episode_seed(self, episode_seed: int) -> None:
        """Make the next reset start from ``episode_seed`` (e.g. to replay a recorded episode)."""
        self._next_episode_seed = int(episode_seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "sim", None) is not None:
            self.sim.close()
            self.sim = None
        super().close(raise_if_closed=raise_if_closed)
