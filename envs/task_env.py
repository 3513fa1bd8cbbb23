"""``TaskEnv``: the TorchRL env base every rl4d suite shares (MuJoCo and ManiSkill): keys, specs, seeding, clock.

A ``TaskEnv`` is an ``EnvBase`` (batch size ``()``) that writes, per step (see docs/CONVENTIONS.md):
``agent_pos`` ``[S]``, ``pixels`` ``[H, W, 3]`` / ``[V, H, W, 3]`` uint8, ``depth`` ``[H, W]`` / ``[V, H, W]``
float32 metres (0 = invalid), ``intrinsics`` ``[3, 3]`` / ``[V, 3, 3]``, ``extrinsics`` ``[4, 4]`` / ``[V, 4, 4]``
(camera-to-world, OpenCV), ``episode_progress`` ``[1]`` (steps taken / max_episode_steps), ``success`` bool
``[1]``, ``reward`` ``[1]``, ``done``/``terminated``/``truncated``, and, when built with a ``FusedPointCloud``,
``point_cloud`` ``[N, C]`` (computed in the step itself from the views just rendered). Only the keys asked for are
written; nothing is rendered when no image key (nor the cloud) is asked for.

What differs per suite is how cameras are checked, posed and rendered: a subclass builds its renderer in
:meth:`TaskEnv._open_cameras`, checks a shifted camera in :meth:`TaskEnv._check_shift` and renders the views in
:meth:`TaskEnv._render_views`. The simulator handle (``sim``: ``reset(episode_seed)``,
``step(action) -> (reward, success, terminated)``, ``agent_pos()``, ``close()``, ``episode_index``,
``episode_seed``) holds the rest.

Seeding: ``set_seed(s)`` seeds a generator that draws one ``episode_seed`` per reset; the simulator is reset with
that seed, so the same ``s`` gives the same sequence of initial states. ``set_next_episode_seed(e)`` forces the
next reset to use episode seed ``e`` (replay a recorded episode).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.cameras import CameraSpec
from envs.tasks import TaskSpec
from envs.transforms.fused import FusedPointCloud

RENDER_KEYS = ("pixels", "depth", "intrinsics", "extrinsics")
PROGRESS_KEY = "episode_progress"
"""``[1]`` float32, steps taken / ``max_episode_steps`` (0 at reset): the agent's own clock."""

View = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""One rendered view: ``(rgb [H, W, 3] uint8, depth [H, W] float32, K [3, 3] float32, T_c2w [4, 4] float32)``."""


class TaskEnv(EnvBase):
    """TorchRL env over a simulator handle with rendered RGB-D views; suites subclass it.

    Args:
        task: the task's ``TaskSpec``.
        sim: its simulator handle.
        cameras: one ``CameraSpec`` per view (V = len(cameras)).
        image_size: ``(H, W)``.
        observations: which of ``agent_pos``, ``episode_progress``, ``pixels``, ``depth``, ``intrinsics``,
            ``extrinsics`` to write (rendering is skipped when none of the image keys is asked for).
        seed: generator seed for episode seeds (``None`` = random).
        max_episode_steps: truncation length (``None`` = the task's default).
        device: where the output tensors live.
        point_cloud: a ``FusedPointCloud`` to write ``point_cloud`` (then ``"point_cloud"`` may be asked for in
            ``observations``; it is computed on ``device``, so ``fps_backend="auto"`` picks torch FPS on CUDA).
    """

    def __init__(
        self,
        task: TaskSpec,
        sim: Any,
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
        self.renderer = None
        self._cameras = list(cameras)
        self._pending_cameras: list[CameraSpec] | None = None
        self._step_count = 0
        self._next_episode_seed: int | None = None
        self._make_specs()
        self._set_seed(seed)
        self._open_cameras()

    # ------------------------------------------------------------------ suite hooks
    def _open_cameras(self) -> None:
        """Build ``self.renderer`` and check every camera in ``self._cameras`` (fail now, not at the first reset)."""
        raise NotImplementedError

    def _check_shift(self, cameras: list[CameraSpec], index: int) -> None:
        """Raise ``ValueError`` if ``cameras[index]`` (a shifted camera) can't be honoured."""
        raise NotImplementedError

    def _render_views(self) -> list[View]:
        """Render every camera of ``self._cameras`` in the current state, one :data:`View` each."""
        raise NotImplementedError

    # ------------------------------------------------------------------ cameras
    @property
    def num_views(self) -> int:
        return len(self._cameras)

    @property
    def cameras(self) -> list[CameraSpec]:
        """The camera specs in use (shift changes appear here after the next reset)."""
        return [dataclasses.replace(c) for c in self._cameras]

    def set_camera_shift(
        self,
        azimuth_deg: float | None = None,
        elevation_deg: float | None = None,
        distance_scale: float | None = None,
        camera_index: int = 0,
        orbit_center=None,
    ) -> CameraSpec:
        """Move view ``camera_index`` on its orbit (absolute values, not increments), from the next reset on.

        ``None`` keeps a value as it is. Raises ``ValueError`` now for a shift that can't be honoured and
        ``IndexError`` for a camera index out of range. Returns the new ``CameraSpec``.
        """
        cameras = self._pending_cameras or self._cameras
        if not 0 <= camera_index < len(cameras):
            raise IndexError(f"camera_index {camera_index} out of range for {len(cameras)} camera(s)")
        requested = {"azimuth_deg": azimuth_deg, "elevation_deg": elevation_deg, "distance_scale": distance_scale,
                     "orbit_center": orbit_center}
        changes = {k: v for k, v in requested.items() if v is not None}
        new = list(cameras)
        new[camera_index] = dataclasses.replace(cameras[camera_index], **changes)  # validates in __post_init__
        self._check_shift(new, camera_index)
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
            out["agent_pos"] = torch.from_numpy(np.asarray(self.sim.agent_pos(), dtype=np.float32))
        if PROGRESS_KEY in self.obs_keys:
            out[PROGRESS_KEY] = torch.tensor([self._step_count / self.max_episode_steps], dtype=torch.float32)
        if not self._renders:
            return out
        views = self._render_views()

        def stack(index: int) -> torch.Tensor:
            arrays = [view[index] for view in views]
            t = torch.from_numpy(arrays[0] if len(arrays) == 1 else np.stack(arrays))
            return t if self._cpu else t.to(self.device)  # on device here so the point cloud is built there

        rendered = dict(zip(RENDER_KEYS, (stack(i) for i in range(len(RENDER_KEYS)))))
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
        action = tensordict.get("action").detach()
        action = action.numpy() if action.device.type == "cpu" else action.cpu().numpy()
        action = action.astype(np.float64)  # numpy cast: cheaper than torch's .to(float64) for a small vector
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
        """Close the renderer (when it has a ``close``) and the simulator, once."""
        renderer = getattr(self, "renderer", None)
        if renderer is not None and hasattr(renderer, "close"):
            renderer.close()
        self.renderer = None
        if getattr(self, "sim", None) is not None:
            self.sim.close()
            self.sim = None
        super().close(raise_if_closed=raise_if_closed)
