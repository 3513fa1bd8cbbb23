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

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from envs.imported_demos import (
    check_episode_ends,
    check_required,
    parse_source,
    source_fingerprint,
    write_imported_demos,
)

__all__ = ["DP3_KEYS", "export_zarr", "import_zarr", "zarr_source_path"]

DP3_KEYS: dict[str, str] = {"point_cloud": "point_cloud", "state": "agent_pos", "action": "action",
                            "img": "pixels", "depth": "depth"}
"""zarr name -> rl4d name for DP3's and Diffusion Policy's buffers (``state`` is DP3's ``agent_pos``)."""


def zarr_source_path(source: str) -> Path | None:
    """``"zarr:PATH"`` (``--data.source``) -> ``PATH``; None for ``"expert"`` (see ``envs.imported_demos``)."""
    parsed = parse_source(source)
    return parsed[1] if parsed is not None and parsed[0] == "zarr" else None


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
    path = Path(path).expanduser().resolve()
    keys = dict(DP3_KEYS if keys is None else keys)
    root = _open(path)
    present = {z: r for z, r in keys.items() if z in root["data"]}
    if "action" not in present.values():
        raise KeyError(f"{path}: no data/ array maps to 'action' (map: {keys}; data/ has {sorted(root['data'])})")
    check_required(tuple(required), set(present.values()), path, list(root["data"]),
                   lambda key: [f"data/{z}" for z, r in keys.items() if r == key] or [f"data/{key}"],
                   max_episode_steps)
    lengths = {z: int(root["data"][z].shape[0]) for z in present}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: data/ arrays differ in length: {lengths}")
    ends = check_episode_ends(root["meta"]["episode_ends"][:], next(iter(lengths.values())), path)
    columns = {r: torch.from_numpy(np.ascontiguousarray(root["data"][z][:])) for z, r in present.items()}
    config = {"source": "zarr", "path": str(path), "files": source_fingerprint(path), "keys": present}
    return write_imported_demos(columns, ends, task, config, path, cache_dir=cache_dir,
                                max_episode_steps=max_episode_steps)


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
