"""``MultiViewDataset``: one cached folder of DiffuView multi-view RGB-D states ``[S, V]``, memory-mapped and checked
on load; splits by demo episode and draws pretraining batches.

The folder layout and the stored columns are described in ``envs/multiview_data.py`` (which builds the folders).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from envs.cache_files import STORAGE_DIR, check_checksums, open_storage, read_metadata, tensors_sha256

__all__ = ["FORMAT_VERSION", "VIEW_KEYS", "MultiViewDataset"]

FORMAT_VERSION = 1
VIEW_KEYS = ("rgb", "depth", "intrinsics", "extrinsics")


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
