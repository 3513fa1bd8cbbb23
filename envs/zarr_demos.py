"""Bring your own demonstrations: DP3 / Diffusion Policy zarr replay buffers in and out of rl4d's demo storage.

The zarr layout both projects write (``ReplayBuffer.save_to_path``)::

    <file>.zarr/
      data/<key>          [T_total, ...]  one row per frame, episodes back to back (point_cloud, state, action, img,
                                          depth, ...)
      meta/episode_ends   [E] int64       cumulative frame counts: episode e holds frames [ends[e-1], ends[e])

rl4d's layout (``envs.demos``): per episode ``L + 1`` rows, the last holding the final observation
(``is_terminal_obs``) with a zero action. On import, the last frame of every zarr episode becomes that final
observation (its action is kept in the column but, as a terminal row, never used as a label or for the action
statistics), so an episode of ``F`` frames gives ``F - 1`` training actions. Export writes every rl4d row as one
frame, so rl4d -> zarr -> rl4d gives back the same rows.

Key names are mapped by a small dict, zarr name -> rl4d name (:data:`DP3_KEYS` by default); unmapped zarr arrays
are ignored. ``episode_progress`` (the episode clock input) is computed from the step index when the task's
episode length is known. An imported buffer becomes a demo folder in the same cache as collected demos (keyed by
the file's path, sizes and modification times, so an edited file is imported again) and loads with the same
per-column checksums.

Our own rather than a dependency on DP3/Diffusion Policy: their ``ReplayBuffer`` classes are not packaged, and the
layout is two zarr groups; the ``zarr`` package does the storage.
"""
from __future__ import annotations

import datetime
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from envs.cache_files import (
    STORAGE_DIR,
    column_checksums,
    column_manifest,
    config_hash,
    publish_folder,
    remove_dead_temp_folders,
    temp_folder_for,
)

__all__ = ["DP3_KEYS", "export_zarr", "import_zarr", "zarr_source_path"]

DP3_KEYS: dict[str, str] = {"point_cloud": "point_cloud", "state": "agent_pos", "action": "action",
                            "img": "pixels", "depth": "depth"}
"""zarr name -> rl4d name for DP3's and Diffusion Policy's buffers (``state`` is DP3's ``agent_pos``)."""

ZARR_PREFIX = "zarr:"
PROGRESS_KEY = "episode_progress"


def zarr_source_path(source: str) -> Path | None:
    """``"zarr:PATH"`` (``--data.source``) -> ``PATH``; None for ``"expert"``."""
    if source == "expert":
        return None
    if not source.startswith(ZARR_PREFIX) or len(source) == len(ZARR_PREFIX):
        raise ValueError(f"data.source must be 'expert' or 'zarr:PATH', got {source!r}")
    return Path(source[len(ZARR_PREFIX):]).expanduser()


def _open(path: Path):
    import zarr

    if not path.exists():
        raise FileNotFoundError(f"zarr buffer {path} does not exist")
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as err:  # zarr raises several types for a folder that is not a group
        raise ValueError(f"{path} is not a readable zarr group ({type(err).__name__}: {err})") from err
    for group in ("data", "meta"):
        if group not in root:
            raise KeyError(f"zarr buffer {path} has no '{group}' group (expected data/<key> and meta/episode_ends)")
    if "episode_ends" not in root["meta"]:
        raise KeyError(f"zarr buffer {path} has no meta/episode_ends")
    return root


def _episode_ends(root, path: Path, num_frames: int) -> np.ndarray:
    ends = np.asarray(root["meta"]["episode_ends"][:], dtype=np.int64)
    if ends.ndim != 1 or len(ends) == 0:
        raise ValueError(f"{path}: meta/episode_ends must be a non-empty 1-D array, got shape {ends.shape}")
    lengths = np.diff(np.concatenate([[0], ends]))
    if (lengths < 2).any():
        bad = int(np.argmax(lengths < 2))
        raise ValueError(f"{path}: meta/episode_ends must increase by >= 2 frames per episode (an action and a final "
                         f"observation); episode {bad} has {int(lengths[bad])} frames")
    if int(ends[-1]) != num_frames:
        raise ValueError(f"{path}: meta/episode_ends ends at frame {int(ends[-1])} but data/ arrays hold "
                         f"{num_frames} frames")
    return ends


def _fingerprint(path: Path) -> list:
    """(relative file, size, mtime_ns) of every file under the buffer: a cheap content key for the cache."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return [[str(p.relative_to(path) if path.is_dir() else p.name), p.stat().st_size, p.stat().st_mtime_ns]
            for p in files]


def import_zarr(path: str | os.PathLike, task: str, keys: Mapping[str, str] | None = None,
                required: tuple[str, ...] = (), max_episode_steps: int | None = None,
                cache_dir: str | os.PathLike | None = None):
    """A DP3 / Diffusion Policy zarr buffer as a :class:`envs.demos.DemoDataset` (imported once, then cached).

    Args:
        path: the ``.zarr`` folder.
        task: the rl4d task the demos are for (recorded in the metadata; evaluation runs on it).
        keys: zarr name -> rl4d name (default :data:`DP3_KEYS`); must map some array to ``action``.
        required: rl4d keys the agent reads; a missing one is a ``KeyError`` naming it and what the file has.
        max_episode_steps: the task's episode length, for ``episode_progress`` (``step / max_episode_steps``).
    """
    from envs.demos import FORMAT_VERSION, DemoDataset, _checksum, _rl4d_version, demo_cache_dir

    path = Path(path).expanduser().resolve()
    keys = dict(DP3_KEYS if keys is None else keys)
    root = _open(path)
    present = {z: r for z, r in keys.items() if z in root["data"]}
    if "action" not in present.values():
        raise KeyError(f"{path}: no data/ array maps to 'action' (map: {keys}; data/ has {sorted(root['data'])})")
    computed = {PROGRESS_KEY} if max_episode_steps else set()
    for key in required:
        if key not in present.values() and key not in computed:
            zarr_names = [z for z, r in keys.items() if r == key] or [key]
            raise KeyError(f"{path}: the agent reads {key!r} but data/ has no {' or '.join(zarr_names)} "
                           f"(data/ has {sorted(root['data'])}; map other names with a key map)")
    config = {"source": "zarr", "path": str(path), "files": _fingerprint(path), "task": task,
              "keys": present, "max_episode_steps": max_episode_steps, "format_version": FORMAT_VERSION}
    key = config_hash(config)
    task_dir = demo_cache_dir(cache_dir) / f"zarr__{task.replace('/', '__')}"
    target = task_dir / key
    if target.exists():
        return DemoDataset.load(target)

    lengths = {z: int(root["data"][z].shape[0]) for z in present}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: data/ arrays differ in length: {lengths}")
    num_frames = next(iter(lengths.values()))
    ends = _episode_ends(root, path, num_frames)
    starts = np.concatenate([[0], ends[:-1]])
    episode = np.repeat(np.arange(len(ends)), ends - starts)
    step = np.arange(num_frames) - np.repeat(starts, ends - starts)
    terminal = np.zeros((num_frames, 1), dtype=bool)
    terminal[ends - 1] = True
    columns = {r: torch.from_numpy(np.ascontiguousarray(root["data"][z][:])) for z, r in present.items()}
    for r, value in columns.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{path}: data/{next(z for z, v in present.items() if v == r)} holds NaN or Inf")
        if value.is_floating_point() and value.dtype != torch.float32:
            columns[r] = value.float()
    if max_episode_steps and PROGRESS_KEY not in columns:
        columns[PROGRESS_KEY] = torch.from_numpy(step / max_episode_steps).float().unsqueeze(-1)
    rows = TensorDict({**columns, "episode": torch.from_numpy(episode), "step": torch.from_numpy(step),
                       "is_terminal_obs": torch.from_numpy(terminal)}, batch_size=[num_frames])

    task_dir.mkdir(parents=True, exist_ok=True)
    remove_dead_temp_folders(task_dir)
    tmp = temp_folder_for(target)
    try:
        tmp.mkdir(parents=True)
        data = rows.memmap(tmp / STORAGE_DIR)
        episode_lengths = [int(n) - 1 for n in ends - starts]
        metadata = {
            "format_version": FORMAT_VERSION, "rl4d_version": _rl4d_version(),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "config": config, "num_rows": num_frames, "episode_lengths": episode_lengths,
            "episode_seeds": [-1] * len(ends),
            "episodes": [{"length": n, "seed": -1, "imported_from": str(path)} for n in episode_lengths],
            "columns": column_manifest(data, tmp / STORAGE_DIR, batch_dims=1),
            "checksum": _checksum(data), "column_checksums": column_checksums(data), "key": key,
        }
        publish_folder(tmp, target, metadata, DemoDataset.load)
    finally:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return DemoDataset.load(target)


def export_zarr(demos, path: str | os.PathLike, keys: Mapping[str, str] | None = None) -> Path:
    """Write an rl4d :class:`~envs.demos.DemoDataset` as a DP3 / Diffusion Policy zarr buffer at ``path``.

    Every row becomes a frame (an episode of ``L`` actions -> ``L + 1`` frames, the last with rl4d's zero action),
    ``keys`` maps zarr name -> rl4d name (default :data:`DP3_KEYS`; columns the demos lack are skipped).
    """
    import zarr

    path = Path(path).expanduser()
    if path.exists():
        raise FileExistsError(f"{path} exists; export to a new path")
    keys = dict(DP3_KEYS if keys is None else keys)
    root = zarr.open_group(str(path), mode="w")
    data, meta = root.create_group("data"), root.create_group("meta")
    columns = demos.data
    for zarr_name, rl4d_name in keys.items():
        if rl4d_name in columns.keys():  # noqa: SIM118 (a TensorDict, not a dict)
            value = columns.get(rl4d_name).numpy()
            chunks = (min(len(value), 100), *value.shape[1:])
            data.create_dataset(zarr_name, data=value, chunks=chunks)
    ends = np.cumsum([n + 1 for n in demos.episode_lengths]).astype(np.int64)
    meta.create_dataset("episode_ends", data=ends)
    return path
