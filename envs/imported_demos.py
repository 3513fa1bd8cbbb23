"""What every demo importer shares: frames -> rl4d's demo rows, the cache folder, and ``--data.source`` parsing.

An importer (``envs.zarr_demos``, ``envs.lerobot_demos``) reads its file format into per-frame columns
``{rl4d key: [T_total, ...]}`` plus the episode boundaries, and hands them to :func:`write_imported_demos`, which
lays them out as collected demos are (``episode``, ``step``, ``is_terminal_obs``: the last frame of each episode is
its final observation, so an episode of F frames trains on F - 1 actions; ``episode_progress`` computed from the
step when the task's episode length is given), writes them to the demo cache with the same metadata and per-column
checksums, and returns the :class:`~envs.demos.DemoDataset`.
"""
from __future__ import annotations

import datetime
import os
import shutil
from collections.abc import Callable, Mapping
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
from envs.demo_sources import IMPORTERS, parse_source

__all__ = ["IMPORTERS", "import_demos", "parse_source", "source_fingerprint", "write_imported_demos"]

PROGRESS_KEY = "episode_progress"


def import_demos(source: str, task: str, **kwargs):
    """Import ``source`` (``kind:PATH``) with its importer; kwargs as :func:`envs.zarr_demos.import_zarr`."""
    import importlib

    parsed = parse_source(source)
    if parsed is None:
        raise ValueError("import_demos needs a 'kind:PATH' source, not 'expert'")
    module, _, function = IMPORTERS[parsed[0]].partition(":")
    return getattr(importlib.import_module(module), function)(parsed[1], task, **kwargs)


def source_fingerprint(path: Path) -> list:
    """(relative file, size, mtime_ns) of every file under ``path``: a cheap content key for the cache."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    return [[str(p.relative_to(path) if path.is_dir() else p.name), p.stat().st_size, p.stat().st_mtime_ns]
            for p in files]


def check_required(required: tuple[str, ...], present: set[str], path: Path, available: list[str],
                   names_for: Callable[[str], list[str]], max_episode_steps: int | None) -> None:
    """KeyError naming the first key the agent reads that the file lacks (``episode_progress`` can be computed)."""
    computed = {PROGRESS_KEY} if max_episode_steps else set()
    for key in required:
        if key not in present and key not in computed:
            raise KeyError(f"{path}: the agent reads {key!r} but the file has no {' or '.join(names_for(key))} "
                           f"(it has {sorted(available)}; map other names with a key map)")


def write_imported_demos(columns: Mapping[str, torch.Tensor], episode_ends: np.ndarray, task: str, config: dict,
                         source: Path, cache_dir: str | os.PathLike | None = None,
                         max_episode_steps: int | None = None):
    """Lay out per-frame ``columns`` ``{key: [T_total, ...]}`` with episodes ending at ``episode_ends`` (cumulative
    frame counts) as demo rows and publish them in the demo cache under ``config``'s key (reused when present)."""
    from envs.demo_collection import _rl4d_version
    from envs.demo_dataset import FORMAT_VERSION, DemoDataset, _checksum, demo_cache_dir

    config = {**config, "task": task, "max_episode_steps": max_episode_steps, "format_version": FORMAT_VERSION}
    key = config_hash(config)
    task_dir = demo_cache_dir(cache_dir) / f"{config['source']}__{task.replace('/', '__')}"
    target = task_dir / key
    if target.exists():
        return DemoDataset.load(target)
    num_frames = int(episode_ends[-1])
    starts = np.concatenate([[0], episode_ends[:-1]])
    counts = episode_ends - starts
    step = np.arange(num_frames) - np.repeat(starts, counts)
    terminal = np.zeros((num_frames, 1), dtype=bool)
    terminal[episode_ends - 1] = True
    columns = dict(columns)
    for name, value in columns.items():
        if value.shape[0] != num_frames:
            raise ValueError(f"{source}: {name!r} holds {value.shape[0]} frames, the episodes {num_frames}")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{source}: {name!r} holds NaN or Inf")
        if value.is_floating_point() and value.dtype != torch.float32:
            columns[name] = value.float()
    if max_episode_steps and PROGRESS_KEY not in columns:
        columns[PROGRESS_KEY] = torch.from_numpy(step / max_episode_steps).float().unsqueeze(-1)
    rows = TensorDict({**columns, "episode": torch.from_numpy(np.repeat(np.arange(len(counts)), counts)),
                       "step": torch.from_numpy(step), "is_terminal_obs": torch.from_numpy(terminal)},
                      batch_size=[num_frames])
    task_dir.mkdir(parents=True, exist_ok=True)
    remove_dead_temp_folders(task_dir)
    tmp = temp_folder_for(target)
    try:
        tmp.mkdir(parents=True)
        data = rows.memmap(tmp / STORAGE_DIR)
        lengths = [int(n) - 1 for n in counts]
        metadata = {
            "format_version": FORMAT_VERSION, "rl4d_version": _rl4d_version(),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "config": config, "num_rows": num_frames, "episode_lengths": lengths,
            "episode_seeds": [-1] * len(counts),
            "episodes": [{"length": n, "seed": -1, "imported_from": str(source)} for n in lengths],
            "columns": column_manifest(data, tmp / STORAGE_DIR, batch_dims=1),
            "checksum": _checksum(data), "column_checksums": column_checksums(data), "key": key,
        }
        publish_folder(tmp, target, metadata, DemoDataset.load)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return DemoDataset.load(target)


def check_episode_ends(ends: np.ndarray, num_frames: int, source: Path) -> np.ndarray:
    """``ends`` as int64 after checking: non-empty, >= 2 frames per episode, ending at ``num_frames``."""
    ends = np.asarray(ends, dtype=np.int64)
    if ends.ndim != 1 or len(ends) == 0:
        raise ValueError(f"{source}: the episode index must give at least one episode, got shape {ends.shape}")
    lengths = np.diff(np.concatenate([[0], ends]))
    if (lengths < 2).any():
        bad = int(np.argmax(lengths < 2))
        raise ValueError(f"{source}: every episode needs >= 2 frames (an action and a final observation); "
                         f"episode {bad} has {int(lengths[bad])} frames")
    if int(ends[-1]) != num_frames:
        raise ValueError(f"{source}: the episodes end at frame {int(ends[-1])} but the data holds {num_frames} "
                         f"frames")
    return ends
