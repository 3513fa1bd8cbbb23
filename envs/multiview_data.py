"""Multi-view RGB-D data for DiffuView pretraining: expert states rendered from many random cameras, cached on disk.

Pipeline: ``collect_demos`` (the task's expert; cached) -> pick ``num_states`` rows (random, seeded) -> replay each
episode once from its recorded seed, and at every picked step render ``V`` random cameras of the *same* simulator
state (one state set, V renders; no re-simulation per view) -> a TensorDict memory map ``[S, V]`` on disk.

Cameras look at a target point (default: the task's workspace-box centre) from a random azimuth / elevation /
distance (``CameraRanges``). They are rendered exactly like ``make_env`` renders a camera whose pose is overridden
(``CameraSpec(name=<default camera>, pose=P)``): same ``MujocoRGBDRenderer`` settings, the task's default scene
camera with its GL pose replaced, so a view at the default camera's pose equals ``make_env``'s observation bit for
bit (tested), and a random view equals ``make_env(cameras=CameraSpec(default, pose=P))``. ManiSkill tasks render
through their default sensor camera moved with ``set_local_pose`` (``envs/multiview_maniskill.py``, the same
guarantees; depth to its 1 mm quantisation); :func:`make_multiview_renderer` picks the suite's renderer.

Stored per view (docs/CONVENTIONS.md camera convention): ``rgb`` uint8 ``[H, W, 3]``, ``depth`` float32 ``[H, W]``
metric z-depth (0 = no geometry; MetaWorld's far floor/skybox is real geometry up to ~85 m away),
``intrinsics`` ``[3, 3]``, ``extrinsics`` ``[4, 4]`` camera-to-world (OpenCV); per state ``episode``, ``step``,
``agent_pos`` (replicated over the view dim so that the table is a plain ``[S, V]`` TensorDict).

Cache: ``<demo cache root>/<task with / -> __>/multiview-<key>/`` (``storage/`` memory map + ``metadata.json``),
the key hashing task, views, image size, camera ranges, number of states, seed, the demos' own cache key and the
format version. Written to a hidden temp folder and renamed into place; damaged files raise errors naming the file
and how to rebuild. ``metadata.json`` holds a SHA-256 of every column, checked on every load like the demo cache's
(folders written before carry one over the small columns and the first state's images, which is what they check).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from common.camera_geometry import look_at
from envs.cache_files import (
    METADATA_FILE,  # noqa: F401 - re-exported: envs.multiview_data.METADATA_FILE
    STORAGE_DIR,
    cache_write,
    check_checksums,
    column_checksums,
    column_manifest,
    config_hash,
    open_storage,
    publish_folder,
    read_metadata,
    temp_folder_for,
    tensors_sha256,
)
from envs.cameras import CameraSpec, resolve_pose
from envs.demos import DemoDataset, collect_demos, demo_cache_dir
from envs.tasks import get_task

__all__ = [
    "CameraRanges",
    "MultiViewDataset",
    "MultiViewRenderer",
    "build_multiview_dataset",
    "default_camera_ranges",
    "make_multiview_renderer",
    "multiview_cache_key",
    "sample_camera_poses",
]

FORMAT_VERSION = 1
FOLDER_PREFIX = "multiview-"
VIEW_KEYS = ("rgb", "depth", "intrinsics", "extrinsics")


# ---------------------------------------------------------------------------------------------------- cameras
@dataclasses.dataclass(frozen=True)
class CameraRanges:
    """Where random pretraining cameras may be (all bounds inclusive, sampled uniformly in these units).

    Attributes:
        azimuth_deg: ``(lo, hi)`` azimuth about the world z axis through the target; with ``azimuth_relative`` it is
            an offset from the default camera's azimuth (``(-90, 90)`` = the default view +- 90 deg), else absolute
            (``(0, 360)`` = all around; 0 = camera on the +x side, counter-clockwise seen from above).
        azimuth_relative: see ``azimuth_deg``.
        elevation_deg: ``(lo, hi)`` angle of the camera above the horizontal plane through the target, in (-90, 90).
        distance_scale: ``(lo, hi)`` camera-to-target distance as a multiple of the default camera's distance.
        target: xyz the cameras look at (world, metres); ``None`` = the task's workspace-box centre.
        target_jitter: half-width (metres) of a uniform cube around ``target`` from which each view's look-at point
            is drawn (0 = every view looks exactly at the target).
        fovy: vertical field of view in degrees; ``None`` = the default camera's.
    """

    azimuth_deg: tuple[float, float] = (-90.0, 90.0)
    azimuth_relative: bool = True
    elevation_deg: tuple[float, float] = (15.0, 60.0)
    distance_scale: tuple[float, float] = (0.8, 1.5)
    target: tuple[float, float, float] | None = None
    target_jitter: float = 0.0
    fovy: float | None = None

    def __post_init__(self) -> None:
        for name in ("azimuth_deg", "elevation_deg", "distance_scale"):
            value = getattr(self, name)
            try:
                lo, hi = (float(v) for v in value)
            except (TypeError, ValueError) as err:
                raise ValueError(
                    f"CameraRanges.{name} must be a (lo, hi) pair of numbers, got {value!r}"
                ) from err
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise ValueError(f"CameraRanges.{name} must be finite with lo <= hi, got {value!r}")
            object.__setattr__(self, name, (lo, hi))
        az_lo, az_hi = self.azimuth_deg
        if az_hi - az_lo > 360.0:
            raise ValueError(f"CameraRanges.azimuth_deg spans more than 360 deg: {self.azimuth_deg}")
        el_lo, el_hi = self.elevation_deg
        if el_lo <= -90.0 or el_hi >= 90.0:
            raise ValueError(
                f"CameraRanges.elevation_deg must lie strictly inside (-90, 90) deg (a camera straight above or "
                f"below the target has no defined 'up'), got {self.elevation_deg}"
            )
        if self.distance_scale[0] <= 0.0:
            raise ValueError(f"CameraRanges.distance_scale must be > 0, got {self.distance_scale}")
        if self.target is not None:
            target = tuple(float(v) for v in self.target)
            if len(target) != 3 or not all(math.isfinite(v) for v in target):
                raise ValueError(
                    f"CameraRanges.target must be a finite xyz triple or None, got {self.target!r}"
                )
            object.__setattr__(self, "target", target)
        if not (math.isfinite(float(self.target_jitter)) and float(self.target_jitter) >= 0.0):
            raise ValueError(f"CameraRanges.target_jitter must be >= 0 metres, got {self.target_jitter}")
        if self.fovy is not None and not 0.0 < float(self.fovy) < 180.0:
            raise ValueError(f"CameraRanges.fovy must be in (0, 180) degrees or None, got {self.fovy}")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


def default_camera_ranges(task: str) -> CameraRanges:
    """Per-suite defaults (chosen by looking at contact sheets, ``scripts/multiview_preview.py``).

    Both suites: the default camera's azimuth +- 90 deg (the robot stands on one side; views from behind it mostly
    show the arm), elevation 15-60 deg. MetaWorld: 0.7-1.2x the default camera's distance (``corner2`` is 1.8 m
    away with a 60 deg field of view; further out the table is a few pixels at 64x64), looking at the workspace
    centre. Adroit: 0.8-1.5x, looking at the workspace centre lowered to z = 0.2 m (between the table and the hand,
    so objects on the table are not at the image's bottom edge). ManiSkill: elevation 20-60 deg (lower views see
    past the floor's edge into empty space), 0.6-1.1x, looking at the workspace centre lowered to z = 0.1 m (the
    sensor's 90 deg field of view leaves the 4 cm cube a few pixels at 64x64 from further away).
    """
    spec = get_task(task)  # KeyError for an unknown task
    if spec.suite == "metaworld":
        return CameraRanges(distance_scale=(0.7, 1.2))
    if spec.suite == "adroit":
        cx, cy, _ = (float(v) for v in spec.workspace_center)
        return CameraRanges(distance_scale=(0.8, 1.5), target=(cx, cy, 0.2))
    if spec.suite == "maniskill":
        cx, cy, _ = (float(v) for v in spec.workspace_center)
        return CameraRanges(elevation_deg=(20.0, 60.0), distance_scale=(0.6, 1.1), target=(cx, cy, 0.1))
    return CameraRanges()


def sample_camera_poses(
    ranges: CameraRanges,
    num_views: int,
    rng: np.random.Generator,
    target: np.ndarray,
    base_azimuth_deg: float,
    base_distance: float,
) -> np.ndarray:
    """``num_views`` random upright look-at poses ``[V, 4, 4]`` (camera-to-world, OpenCV) around ``target``."""
    target = np.asarray(target, dtype=np.float64)
    az = rng.uniform(*ranges.azimuth_deg, size=num_views)
    if ranges.azimuth_relative:
        az = az + base_azimuth_deg
    el = rng.uniform(*ranges.elevation_deg, size=num_views)
    dist = rng.uniform(*ranges.distance_scale, size=num_views) * base_distance
    jitter = rng.uniform(-1.0, 1.0, size=(num_views, 3)) * float(ranges.target_jitter)
    poses = np.empty((num_views, 4, 4), dtype=np.float32)
    for v in range(num_views):
        a, e = math.radians(az[v]), math.radians(el[v])
        direction = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        look = target + jitter[v]
        poses[v] = look_at(look + dist[v] * direction, look)
    return poses


# ---------------------------------------------------------------------------------------------------- rendering
class MultiViewRenderer:
    """Renders any camera poses of an env's *current* simulator state, exactly as ``make_env`` would.

    It uses ``MujocoRGBDRenderer`` with ``make_env``'s settings and the task's default scene camera with its GL pose
    overridden (the path ``make_env`` takes for ``CameraSpec(name=default, pose=P)``), so shading matches too.

    Args:
        env: an env built by ``envs.make_env`` (it may render nothing itself: ``observations=("agent_pos",)``).
        image_size: ``(H, W)``.
        fovy: field of view override in degrees (``None`` = the default camera's).
    """

    def __init__(self, env, image_size: tuple[int, int], fovy: float | None = None) -> None:
        from envs.factory import get_sim
        from envs.mujoco_renderer import MujocoRGBDRenderer

        if len(image_size) != 2 or min(int(s) for s in image_size) <= 0:
            raise ValueError(f"image_size must be (H, W) with positive sizes, got {image_size}")
        self.sim = get_sim(env)
        self.task = env.task
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.renderer = MujocoRGBDRenderer(self.sim.model, *self.image_size)
        self.cam_id = self.renderer.named_camera_id(self.task.default_camera)
        self.fovy = float(fovy) if fovy is not None else float(self.sim.model.cam_fovy[self.cam_id])
        self.intrinsics = self.renderer.intrinsics(self.fovy)

    def default_pose(self) -> np.ndarray:
        """The default camera's camera-to-world pose in the current state (upright, as ``make_env`` renders it)."""
        base = self.renderer.camera_pose(self.sim.data, self.cam_id)
        return resolve_pose(CameraSpec(name=self.task.default_camera), base, self.task.workspace_center)

    def render(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``poses [V, 4, 4]`` -> ``(rgb [V, H, W, 3] uint8, depth [V, H, W] float32)`` of the current state."""
        poses = np.asarray(poses, dtype=np.float32).reshape(-1, 4, 4)
        h, w = self.image_size
        rgb = np.empty((len(poses), h, w, 3), dtype=np.uint8)
        depth = np.empty((len(poses), h, w), dtype=np.float32)
        for v, pose in enumerate(poses):
            self.renderer.update_scene(self.sim.data, self.cam_id, pose, self.fovy)
            rgb[v], depth[v] = self.renderer.render_current()
        return rgb, depth

    def close(self) -> None:
        self.renderer.close()


# ---------------------------------------------------------------------------------------------------- dataset
def _rebuild_hint(path: Path) -> str:
    return (f"rebuild it with --data.rebuild True in recipes/diffuview_pretrain.py (build_multiview_dataset(..., "
            f"rebuild=True) in Python) or delete {path}")


def _checksum(store: TensorDictBase) -> str:
    """The checksum of folders written before per-column checksums: the small columns and the first state's
    images (kept so older rl4d versions still read new folders)."""
    small = [store.get(key) for key in ("episode", "step", "intrinsics", "extrinsics")]
    return tensors_sha256(small + [store.get(key)[0] for key in ("rgb", "depth")])


class MultiViewDataset:
    """Multi-view RGB-D states ``[S, V]`` (memory-mapped), as built by :func:`build_multiview_dataset`.

    Attributes:
        path: the cache folder.
        metadata: the parsed ``metadata.json``.
        state_ids: indices (into the stored table) of the states in this dataset (all, or a :meth:`split` part).
    """

    def __init__(
        self, path: Path, store: TensorDictBase, metadata: dict, state_ids: torch.Tensor | None = None
    ):
        self.path, self._store, self.metadata = Path(path), store, metadata
        n = store.shape[0]
        self.state_ids = (
            torch.arange(n) if state_ids is None else torch.as_tensor(state_ids, dtype=torch.int64)
        )
        self._tensors: TensorDictBase | None = None

    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True) -> MultiViewDataset:
        """Open a multi-view folder; missing/damaged files raise ``FileNotFoundError``/``ValueError`` naming them."""
        path = Path(path).expanduser()
        hint = _rebuild_hint(path)
        metadata, (columns, shape) = read_metadata(
            path,
            "multi-view",
            hint,
            FORMAT_VERSION,
            lambda m: (m["columns"], [int(m["num_states"]), int(m["views_per_state"])]),
        )
        store = open_storage(path, columns, "multi-view", hint)
        if list(store.batch_size) != shape:
            raise ValueError(
                f"multi-view storage {path / STORAGE_DIR} has shape {list(store.batch_size)}, metadata says "
                f"{shape}; {hint}"
            )
        if verify:
            check_checksums(path, store, metadata, "multi-view", hint, _checksum)
        return cls(path, store, metadata)

    # ------------------------------------------------------------------ views of the data
    def __len__(self) -> int:
        return int(self.state_ids.numel())

    @property
    def task(self) -> str:
        return self.metadata["config"]["task"]

    @property
    def views_per_state(self) -> int:
        return int(self._store.shape[1])

    @property
    def image_size(self) -> tuple[int, int]:
        return tuple(self._store.get("rgb").shape[2:4])

    @property
    def tensors(self) -> TensorDictBase:
        """TensorDict ``[S, V]``: ``rgb`` uint8 ``[S, V, H, W, 3]``, ``depth`` ``[S, V, H, W]``, ``intrinsics``
        ``[S, V, 3, 3]``, ``extrinsics`` ``[S, V, 4, 4]``, ``episode``/``step`` int64 ``[S, V]``, ``agent_pos``
        ``[S, V, D]``. The full dataset is the memory map itself; a split part is gathered into memory once."""
        if len(self) == self._store.shape[0] and bool((self.state_ids == torch.arange(len(self))).all()):
            return self._store
        if self._tensors is None:
            self._tensors = self._store[self.state_ids]
        return self._tensors

    @property
    def episodes(self) -> list[int]:
        """Sorted ids of the demo episodes whose states are in this dataset."""
        ep = self._store.get("episode")[:, 0].as_subclass(torch.Tensor)
        return sorted(set(ep[self.state_ids].tolist()))

    def split(
        self, holdout_fraction: float = 0.1, seed: int = 0
    ) -> tuple[MultiViewDataset, MultiViewDataset]:
        """``(train, holdout)`` by demo episode (no episode in both), deterministic given ``seed``."""
        from envs.window_sampler import split_episodes

        _, hold_eps = split_episodes(self.episodes, val_fraction=holdout_fraction, seed=seed)
        ep = self._store.get("episode")[:, 0].as_subclass(torch.Tensor)[self.state_ids]
        hold_mask = torch.isin(ep, torch.tensor(hold_eps, dtype=torch.int64))
        return (
            MultiViewDataset(self.path, self._store, self.metadata, self.state_ids[~hold_mask]),
            MultiViewDataset(self.path, self._store, self.metadata, self.state_ids[hold_mask]),
        )

    def sample_batch(
        self,
        batch_size: int,
        generator: torch.Generator | None = None,
        num_views: int | None = None,
        device: torch.device | str = "cpu",
        channels_first: bool = True,
    ) -> TensorDict:
        """A random pretraining batch (states drawn with replacement) in ``MultiViewDiffusion``'s format.

        Returns a TensorDict ``[B, V']``: ``rgb`` uint8 ``[B, V', 3, H, W]`` (``[B, V', H, W, 3]`` with
        ``channels_first=False``), ``depth [B, V', H, W]``, ``intrinsics [B, V', 3, 3]``, ``extrinsics
        [B, V', 4, 4]``, ``episode``, ``step``. ``num_views`` < V takes a random subset of each state's views.
        """
        if len(self) == 0:
            raise ValueError("this MultiViewDataset is empty (an empty split?)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        v_all = self.views_per_state
        num_views = v_all if num_views is None else int(num_views)
        if not 1 <= num_views <= v_all:
            raise ValueError(f"num_views must be in [1, {v_all}], got {num_views}")
        pick = torch.randint(len(self), (batch_size,), generator=generator)
        rows = self.state_ids[pick]
        batch = self._store.select("rgb", "depth", "intrinsics", "extrinsics", "episode", "step")[rows]
        batch = batch.apply(lambda t: t.as_subclass(torch.Tensor))
        if num_views < v_all:
            order = torch.rand(batch_size, v_all, generator=generator).argsort(dim=1)[:, :num_views]
            batch = TensorDict(
                {
                    k: torch.take_along_dim(t, order.view(*order.shape, *[1] * (t.dim() - 2)), 1)
                    for k, t in batch.items()
                },
                batch_size=[batch_size, num_views],
            )
        if channels_first:
            batch.set("rgb", batch.get("rgb").permute(0, 1, 4, 2, 3).contiguous(), inplace=False)
        return batch.to(device)

    def __repr__(self) -> str:
        h, w = self.image_size
        return (
            f"MultiViewDataset({self.task!r}, states={len(self)}, views={self.views_per_state}, size={h}x{w}, "
            f"path={str(self.path)!r})"
        )


# ---------------------------------------------------------------------------------------------------- building
def multiview_config(
    task: str,
    num_states: int,
    views_per_state: int,
    image_size: tuple[int, int],
    seed: int,
    camera_ranges: CameraRanges,
    demos_key: str,
) -> dict:
    """Everything that changes the generated data (hashed into the cache key)."""
    return {
        "task": task,
        "num_states": int(num_states),
        "views_per_state": int(views_per_state),
        "image_size": [int(image_size[0]), int(image_size[1])],
        "seed": int(seed),
        "camera_ranges": camera_ranges.to_dict(),
        "demos_key": str(demos_key),
        "format_version": FORMAT_VERSION,
    }


def multiview_cache_key(config: dict) -> str:
    """16 hex digits of the SHA-256 of the canonical JSON of a :func:`multiview_config`."""
    return config_hash(config)


def _pick_states(demos: DemoDataset, num_states: int, seed: int) -> list[tuple[int, int]]:
    """``num_states`` distinct ``(episode, step)`` rows (terminal observations included), sorted, seeded."""
    rows = [(e, t) for e, n in enumerate(demos.episode_lengths) for t in range(n + 1)]
    if num_states > len(rows):
        raise ValueError(
            f"num_states={num_states} exceeds the {len(rows)} states of {demos.num_episodes} demo episodes; "
            f"collect more episodes (demos_kwargs=dict(num_episodes=...)) or ask for fewer states"
        )
    chosen = np.random.default_rng([int(seed), 0x6D76]).choice(len(rows), size=num_states, replace=False)
    return [rows[i] for i in sorted(chosen.tolist())]


def _replay_env(task: str, demos: DemoDataset, image_size: tuple[int, int]):
    """An env like the demos' one that renders nothing (we render ourselves). ManiSkill's sensor cameras are built
    at the env's ``image_size``, so there it is the dataset's."""
    from envs.factory import make_env

    kwargs = dict(demos.metadata["config"].get("env_kwargs") or {})
    for key in ("cameras", "image_size", "num_points", "point_cloud_rgb", "fps_backend"):
        kwargs.pop(key, None)
    kwargs["observations"] = ("agent_pos",)
    if get_task(task).suite == "maniskill":
        kwargs["image_size"] = tuple(image_size)
    return make_env(task, seed=0, **kwargs)


def make_multiview_renderer(env, image_size: tuple[int, int], fovy: float | None = None):
    """The renderer of ``env``'s suite: :class:`MultiViewRenderer` (MuJoCo suites) or
    ``envs.multiview_maniskill.ManiSkillMultiViewRenderer``; both offer ``intrinsics``, ``default_pose()``,
    ``render(poses [V, 4, 4]) -> (rgb, depth)`` and ``close()``, rendering as ``make_env`` does."""
    if env.task.suite == "maniskill":
        from envs.multiview_maniskill import ManiSkillMultiViewRenderer  # imports SAPIEN only here

        return ManiSkillMultiViewRenderer(env, image_size, fovy=fovy)
    return MultiViewRenderer(env, image_size, fovy=fovy)


def _generate_into(
    storage: Path,
    task: str,
    demos: DemoDataset,
    picks: list[tuple[int, int]],
    views: int,
    image_size: tuple[int, int],
    ranges: CameraRanges,
    seed: int,
    progress: bool,
) -> tuple[TensorDictBase, dict]:
    from tqdm.auto import tqdm

    spec = get_task(task)
    h, w = image_size
    num_states = len(picks)
    env = _replay_env(task, demos, image_size)
    try:
        renderer = make_multiview_renderer(env, image_size, fovy=ranges.fovy)
    except Exception:
        env.close()
        raise
    try:
        env.reset()  # a state to measure the default camera in (scene cameras of these tasks are static)
        target = np.asarray(
            ranges.target if ranges.target is not None else spec.workspace_center, dtype=np.float64
        )
        default = renderer.default_pose().astype(np.float64)
        offset = default[:3, 3] - target
        base_distance = float(np.linalg.norm(offset))
        base_azimuth = math.degrees(math.atan2(offset[1], offset[0]))
        agent_dim = int(env.observation_spec["agent_pos"].shape[-1])
        template = TensorDict(
            {
                "rgb": torch.zeros(num_states, views, h, w, 3, dtype=torch.uint8),
                "depth": torch.zeros(num_states, views, h, w, dtype=torch.float32),
                "intrinsics": torch.zeros(num_states, views, 3, 3, dtype=torch.float32),
                "extrinsics": torch.zeros(num_states, views, 4, 4, dtype=torch.float32),
                "episode": torch.zeros(num_states, views, dtype=torch.int64),
                "step": torch.zeros(num_states, views, dtype=torch.int64),
                "agent_pos": torch.zeros(num_states, views, agent_dim, dtype=torch.float32),
            },
            batch_size=[num_states, views],
        )
        store = template.memmap_like(prefix=storage)
        del template
        k = torch.from_numpy(renderer.intrinsics)
        has_agent_pos = "agent_pos" in demos.data.keys()  # noqa: SIM118 (TensorDict)
        by_episode: dict[int, list[tuple[int, int]]] = {}
        for s, (e, t) in enumerate(picks):
            by_episode.setdefault(e, []).append((s, t))
        bar = tqdm(total=num_states, desc=f"multiview {task}", disable=not progress, unit="state")
        start = time.perf_counter()
        try:
            for e, items in by_episode.items():
                actions = demos.actions(e)
                stored_pos = (
                    demos.episode(e).get("agent_pos").as_subclass(torch.Tensor) if has_agent_pos else None
                )
                env.base_env.set_next_episode_seed(int(demos.episode_seeds[e]))
                td = env.reset()
                now = 0
                for s, t in items:
                    while now < t:
                        td.set("action", actions[now])
                        td = env.step(td).get("next")
                        now += 1
                    pos = td.get("agent_pos")
                    if stored_pos is not None and not torch.allclose(pos, stored_pos[t], atol=1e-4):
                        raise RuntimeError(
                            f"{task}: replay of demo episode {e} diverged at step {t} (agent_pos differs by "
                            f"{(pos - stored_pos[t]).abs().max():.2e}); the demos may come from another simulator "
                            f"version: rebuild them with collect_demos(..., rebuild=True)"
                        )
                    poses = sample_camera_poses(
                        ranges,
                        views,
                        np.random.default_rng([int(seed), s]),
                        target,
                        base_azimuth,
                        base_distance,
                    )
                    rgb, depth = renderer.render(poses)
                    store[s] = TensorDict(
                        {
                            "rgb": torch.from_numpy(rgb),
                            "depth": torch.from_numpy(depth),
                            "intrinsics": k.expand(views, 3, 3),
                            "extrinsics": torch.from_numpy(poses),
                            "episode": torch.full((views,), e, dtype=torch.int64),
                            "step": torch.full((views,), t, dtype=torch.int64),
                            "agent_pos": pos.expand(views, agent_dim),
                        },
                        batch_size=[views],
                    )
                    bar.update(1)
                    rate = bar.n / max(time.perf_counter() - start, 1e-9)
                    bar.set_postfix(views_per_s=f"{rate * views:.1f}")
        finally:
            bar.close()
        seconds = time.perf_counter() - start
    finally:
        renderer.close()
        env.close()
    stats = {
        "seconds": round(seconds, 3),
        "states_per_s": round(num_states / max(seconds, 1e-9), 3),
        "views_per_s": round(num_states * views / max(seconds, 1e-9), 3),
        "default_camera_pose": default.round(6).tolist(),
        "target": target.tolist(),
        "base_distance": base_distance,
        "base_azimuth_deg": base_azimuth,
    }
    return store, stats


def build_multiview_dataset(
    task: str,
    num_states: int = 1000,
    views_per_state: int = 8,
    image_size: tuple[int, int] = (64, 64),
    seed: int = 0,
    camera_ranges: CameraRanges | None = None,
    demos: DemoDataset | None = None,
    demos_kwargs: dict | None = None,
    cache_dir: str | os.PathLike | None = None,
    rebuild: bool = False,
    progress: bool = True,
) -> MultiViewDataset:
    """Multi-view RGB-D states of ``task``'s expert demos from random cameras, generated once and cached.

    Args:
        task: e.g. ``"metaworld/pick-place-v3"`` (all MetaWorld experts work; Adroit: relocate and pen; ManiSkill:
            every task with an expert, rendered by ``envs/multiview_maniskill.py``).
        num_states: states S drawn (distinct, seeded) from all demo rows, terminal observations included.
        views_per_state: V random cameras per state (DiffuView uses N + M = 8).
        image_size: ``(H, W)``.
        seed: drives the state choice and every camera (same arguments -> identical data).
        camera_ranges: ``CameraRanges`` (default ``default_camera_ranges(task)``).
        demos: use these demonstrations; otherwise ``collect_demos(task, **demos_kwargs)`` is called with defaults
            ``num_episodes=max(2, ceil(num_states / 25))``, ``seed=seed``, ``env_kwargs={"observations":
            ("agent_pos",)}`` (no rendering while collecting), ``cache_dir=cache_dir``, ``progress=progress``.
        cache_dir: cache root shared with the demos (default ``$RL4D_CACHE/demos`` or ``~/.cache/rl4d/demos``).
        rebuild: regenerate even when a cached folder with the same key exists.
        progress: tqdm bars.
    """
    spec = get_task(task)
    if int(num_states) < 1:
        raise ValueError(f"num_states must be >= 1, got {num_states}")
    if int(views_per_state) < 1:
        raise ValueError(f"views_per_state must be >= 1, got {views_per_state}")
    if len(image_size) != 2 or min(int(s) for s in image_size) <= 0:
        raise ValueError(f"image_size must be (H, W) with positive sizes, got {image_size}")
    ranges = camera_ranges if camera_ranges is not None else default_camera_ranges(task)
    if not isinstance(ranges, CameraRanges):
        raise TypeError(f"camera_ranges must be a CameraRanges, got {type(ranges).__name__}")
    if demos is None:
        kwargs: dict[str, Any] = {
            "num_episodes": max(2, math.ceil(int(num_states) / 25)),
            "seed": int(seed),
            "env_kwargs": {"observations": ("agent_pos",)},
            "cache_dir": cache_dir,
            "progress": progress,
        }
        kwargs.update(demos_kwargs or {})
        demos = collect_demos(task, **kwargs)
    elif demos_kwargs:
        raise ValueError("pass either demos or demos_kwargs, not both")
    if demos.task != spec.name and demos.task != task:
        raise ValueError(f"demos are of task {demos.task!r}, not {task!r}")
    demos_key = demos.metadata.get("key") or hashlib.sha256(str(demos.path).encode()).hexdigest()[:16]
    config = multiview_config(task, num_states, views_per_state, image_size, seed, ranges, demos_key)
    key = multiview_cache_key(config)
    task_dir = demo_cache_dir(cache_dir) / task.replace("/", "__")
    target = task_dir / f"{FOLDER_PREFIX}{key}"
    if target.exists() and not rebuild:
        return MultiViewDataset.load(target)

    picks = _pick_states(demos, int(num_states), int(seed))
    task_dir.mkdir(parents=True, exist_ok=True)
    tmp = temp_folder_for(target)
    with cache_write(tmp, "multi-view cache", target):
        store, stats = _generate_into(
            tmp / STORAGE_DIR,
            task,
            demos,
            picks,
            int(views_per_state),
            tuple(image_size),
            ranges,
            seed,
            progress,
        )
        columns = column_manifest(store, tmp / STORAGE_DIR, batch_dims=2)
        metadata = {
            "format_version": FORMAT_VERSION,
            "key": key,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "config": config,
            "num_states": int(num_states),
            "views_per_state": int(views_per_state),
            "demos_path": str(demos.path),
            "num_demo_episodes": demos.num_episodes,
            "generation": stats,
            "columns": columns,
            "checksum": _checksum(store),
            "column_checksums": column_checksums(store),
        }
        del store
        publish_folder(tmp, target, metadata, MultiViewDataset.load)
    return MultiViewDataset.load(target)
