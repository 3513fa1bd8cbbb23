"""Multi-view RGB-D data for DiffuView pretraining: expert states rendered from many random cameras, cached on disk.

Pipeline: ``collect_demos`` (the task's expert; cached) -> pick ``num_states`` rows (random, seeded) -> replay each
episode once from its recorded seed, and at every picked step render ``V`` random cameras of the *same* simulator
state (one state set, V renders; no re-simulation per view) -> a TensorDict memory map ``[S, V]`` on disk.

This module is the one import for all of it; the parts live by responsibility in ``envs/multiview_cameras.py``
(``CameraRanges``, ``sample_camera_poses``: where the random cameras are), ``envs/multiview_renderer.py`` (the one
render loop, ``make_multiview_renderer``) with its simulator hooks ``envs/multiview_mujoco.py``
(``MultiViewRenderer``) and ``envs/multiview_maniskill.py``, and ``envs/multiview_dataset.py`` (``MultiViewDataset``:
open and check a cached folder, draw batches); building the folders is here.

Cameras look at a target point (default: the task's workspace-box centre) from a random azimuth / elevation /
distance (``CameraRanges``). They are rendered exactly like ``make_env`` renders a camera whose pose is overridden
(``CameraSpec(name=<default camera>, pose=P)``): same ``MujocoRGBDRenderer`` settings, the task's default scene
camera with its GL pose replaced, so a view at the default camera's pose equals ``make_env``'s observation bit for
bit (tested), and a random view equals ``make_env(cameras=CameraSpec(default, pose=P))``. ManiSkill tasks render
through their default sensor camera moved with ``set_local_pose`` (the same guarantees; depth to its 1 mm
quantisation); :func:`make_multiview_renderer` picks the suite's renderer.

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

from envs.cache_files import (
    METADATA_FILE,  # noqa: F401 - re-exported: envs.multiview_data.METADATA_FILE
    STORAGE_DIR,
    cache_write,
    column_checksums,
    column_manifest,
    config_hash,
    publish_folder,
    temp_folder_for,
)
from envs.demos import DemoDataset, collect_demos, demo_cache_dir
from envs.multiview_cameras import CameraRanges, default_camera_ranges, sample_camera_poses
from envs.multiview_dataset import FORMAT_VERSION, VIEW_KEYS, MultiViewDataset, _checksum  # noqa: F401 - re-exported
from envs.multiview_mujoco import MultiViewRenderer
from envs.multiview_renderer import make_multiview_renderer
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

FOLDER_PREFIX = "multiview-"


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
