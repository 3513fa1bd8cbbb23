"""``DemoDataset``: one cached folder of expert demonstrations, opened memory-mapped and checked on load.

The folder layout and the row layout are described in ``envs/demos.py`` (and docs/CONVENTIONS.md,
"Demonstrations"). Collection lives in ``envs/demo_collection.py``, replay in ``envs/demo_replay.py``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from envs.cache_files import check_checksums, open_storage, read_metadata, tensors_sha256

__all__ = ["DEFAULT_CACHE", "EXECUTED_ACTION", "FORMAT_VERSION", "DemoDataset", "demo_cache_dir"]

FORMAT_VERSION = 1
EXECUTED_ACTION = ("expert", "executed_action")  # present when demos were collected with execution noise
DEFAULT_CACHE = "~/.cache/rl4d/demos"



def demo_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path:
    """The demo cache root: ``cache_dir``, else ``$RL4D_CACHE/demos``, else ``~/.cache/rl4d/demos``."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    if os.environ.get("RL4D_CACHE"):
        return Path(os.environ["RL4D_CACHE"]).expanduser() / "demos"
    return Path(DEFAULT_CACHE).expanduser()


def _checksum(data: TensorDictBase) -> str:
    """The checksum of caches written before per-column checksums (kept so older rl4d versions still read)."""
    return tensors_sha256(data.get(key) for key in ("episode", "step", "action"))


def _rebuild_hint(path: Path) -> str:
    return (f"rebuild it with --data.rebuild True in the recipes (collect_demos(..., rebuild=True) in Python) or "
            f"delete {path}")


class DemoDataset:
    """Flat expert demonstrations on disk (memory-mapped), as loaded by :meth:`load` or :func:`collect_demos`.

    Attributes:
        path: the cache folder.
        data: the flat transition TensorDict ``[N]`` (memory-mapped, read it like any TensorDict).
        metadata: the parsed ``metadata.json``.
    """

    def __init__(self, path: Path, data: TensorDictBase, metadata: dict):
        self.path, self.data, self.metadata = Path(path), data, metadata

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True) -> DemoDataset:
        """Open a demo folder. Missing/corrupt files raise ``FileNotFoundError``/``ValueError`` naming the file."""
        path = Path(path).expanduser()
        hint = _rebuild_hint(path)
        metadata, (num_rows, columns) = read_metadata(
            path, "demo", hint, FORMAT_VERSION, lambda m: (int(m["num_rows"]), m["columns"])
        )
        data = open_storage(path, columns, "demo", hint)[:num_rows]
        if verify:
            check_checksums(path, data, metadata, "demo", hint, _checksum)
        return cls(path, data, metadata)

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return self.data.shape[0]

    @property
    def task(self) -> str:
        return self.metadata["config"]["task"]

    @property
    def num_episodes(self) -> int:
        return len(self.metadata["episode_lengths"])

    @property
    def episode_lengths(self) -> list[int]:
        """Actions per episode (each episode has one more row: its final observation)."""
        return list(self.metadata["episode_lengths"])

    @property
    def episode_seeds(self) -> list[int]:
        return list(self.metadata["episode_seeds"])

    def episode(self, index: int) -> TensorDictBase:
        """Rows of episode ``index`` (``L + 1`` rows, the last is the final observation)."""
        if not 0 <= index < self.num_episodes:
            raise IndexError(f"episode {index} out of range for {self.num_episodes} episodes")
        first = int(np.sum([n + 1 for n in self.episode_lengths[:index]], dtype=np.int64))
        return self.data[first : first + self.episode_lengths[index] + 1]

    def actions(self, index: int) -> torch.Tensor:
        """The executed actions of episode ``index``: ``[L, A]`` (with execution noise these differ from the
        ``action`` labels)."""
        rows = self.episode(index)
        key = EXECUTED_ACTION if EXECUTED_ACTION in rows.keys(include_nested=True) else "action"
        return rows.get(key)[:-1].as_subclass(torch.Tensor).clone()

    def replay_buffer(self, batch_size: int | None = None, sampler: Any = None):
        """A TorchRL ``ReplayBuffer`` over this table (``TensorStorage`` on the memory map, no copy)."""
        from torchrl.data import ReplayBuffer, TensorStorage

        kwargs = {"sampler": sampler} if sampler is not None else {}
        return ReplayBuffer(
            storage=TensorStorage(self.data, max_size=len(self)), batch_size=batch_size, **kwargs
        )

    def replay(self, index: int, env_kwargs: dict | None = None) -> TensorDict:
        """Re-run episode ``index`` (its actions from its seed) in an env built with ``env_kwargs``
        (default: the kwargs it was collected with), e.g. to render other cameras. Same layout as ``episode``."""
        # imported here: demo_replay imports demo_collection, which imports this module
        from envs.demo_replay import replay_episode

        cfg = self.metadata["config"]
        kwargs = cfg["env_kwargs"] if env_kwargs is None else env_kwargs
        return replay_episode(self.task, self.episode_seeds[index], self.actions(index), env_kwargs=kwargs)

    def __repr__(self) -> str:
        return f"DemoDataset({self.task!r}, episodes={self.num_episodes}, rows={len(self)}, path={str(self.path)!r})"
