"""Training windows over flat demonstrations, in Diffusion Policy's layout (docs/CONVENTIONS.md, "Training windows").

Timeline for a window starting at action step ``s`` (``To = n_obs_steps``, ``Ta = n_action_steps``,
``Tp = horizon``, current step ``t = s + To - 1``)::

    index:     s        s+1   ...  t=s+To-1   t+1  ...   s+Tp-1
    obs:       o_s      ...        o_t                           (To frames, oldest first)
    action:    a_s      a_s+1 ...  a_t        a_t+1 ...  a_s+Tp-1 (Tp actions)
    executed:                      a_t ... a_t+Ta-1
    next_obs:                                 o_t+1

Per episode of ``L`` actions (rows ``0..L-1``, plus its terminal-observation row ``L``), the valid starts are
``s in [-(To-1), min(L - Tp + Ta - 1, L - To)]`` -- Diffusion Policy's ``pad_before = To-1``,
``pad_after = Ta-1``, with the extra bound that the current step ``t`` is a real (non-terminal) step. Observation
frames before the episode start repeat frame 0; action indices outside ``[0, L-1]`` repeat the nearest real
action and are flagged in ``action_is_pad`` (before the start as well as after the end: neither was executed by
the expert at that time). ``next_obs`` is ``o_{t+1}``, which always exists because the final observation of each
episode is stored (row ``L``, ``is_terminal_obs=True``); ``next_is_pad`` is ``True`` only for data without it.

Why a gatherer of its own and not a ``torchrl.data.Sampler``: a replay-buffer sampler returns *one* index into the
storage, and the buffer then gathers every key at every index. This batch has three time extents (``To`` obs
frames, ``Tp`` actions, one next frame), so a sampler would have to fetch all ``Tp`` (+1) frames of the point
clouds/images and drop most of them -- that over-fetch is a large part of why ``SliceSampler`` is slow here.
``WindowSampler`` precomputes the valid starts once and gathers each key group with ``index_select`` from
whole-dataset tensors (kept in memory, optionally on the training device): 20-90x faster than SliceSampler
for a DP3-shaped batch on the project CPU (``benchmarks/sampler_speed.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from envs.timeline import check_timeline

__all__ = ["WindowSampler", "episode_table", "split_episodes"]

NestedKey = str | tuple[str, ...]


def _as_table(dataset: Any) -> TensorDictBase:
    """The flat transition TensorDict of a ``DemoDataset`` (its ``.data``) or a TensorDict itself."""
    data = getattr(dataset, "data", dataset)
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"dataset must be a DemoDataset or a flat TensorDict, got {type(dataset).__name__}")
    if data.batch_dims != 1:
        raise ValueError(
            f"demonstration TensorDict must be flat (batch_size [N]), got {tuple(data.batch_size)}"
        )
    for key in ("episode", "step"):
        if key not in data.keys():  # noqa: SIM118 - explicit key views on TensorDicts
            raise KeyError(f"demonstration TensorDict lacks {key!r}; it has {sorted(map(str, data.keys()))}")
    return data


def episode_table(dataset: Any) -> dict[str, torch.Tensor]:
    """Per-episode layout of a flat demonstration table (rows must be grouped by episode, steps ascending).

    Returns int64 tensors ``[E]``: ``episode`` (ids), ``first_row``, ``num_actions`` (``L``, non-terminal rows)
    and ``has_terminal`` (bool: the episode's final observation row is present).
    """
    data = _as_table(dataset)
    episode = data.get("episode").reshape(-1).to("cpu", torch.int64)
    step = data.get("step").reshape(-1).to("cpu", torch.int64)
    n = episode.numel()
    if n == 0:
        raise ValueError("demonstration table is empty")
    if "is_terminal_obs" in data.keys():  # noqa: SIM118
        terminal = data.get("is_terminal_obs").reshape(-1).to("cpu", torch.bool)
    else:
        terminal = torch.zeros(n, dtype=torch.bool)
    change = torch.ones(n, dtype=torch.bool)
    change[1:] = episode[1:] != episode[:-1]
    first_row = torch.nonzero(change).reshape(-1)
    ids = episode[first_row]
    if ids.unique().numel() != ids.numel():
        raise ValueError("demonstration rows are not grouped by episode (an episode id appears in two runs)")
    counts = torch.diff(torch.cat([first_row, torch.tensor([n])]))
    expected_step = torch.arange(n) - torch.repeat_interleave(first_row, counts)
    if not torch.equal(step, expected_step):
        bad = int(torch.nonzero(step != expected_step)[0])
        raise ValueError(
            f"row {bad}: step {int(step[bad])} but expected {int(expected_step[bad])} (steps must be 0..)"
        )
    last_row = first_row + counts - 1
    has_terminal = terminal[last_row]
    terminal_count = torch.zeros(len(ids), dtype=torch.int64).index_add_(
        0, torch.repeat_interleave(torch.arange(len(ids)), counts), terminal.to(torch.int64)
    )
    if torch.any(terminal_count > has_terminal.to(torch.int64)):
        raise ValueError("is_terminal_obs may only mark the last row of an episode")
    num_actions = counts - has_terminal.to(torch.int64)
    return {"episode": ids, "first_row": first_row, "num_actions": num_actions, "has_terminal": has_terminal}


def split_episodes(
    episodes: int | Sequence[int] | Any, val_fraction: float = 0.1, seed: int = 0, min_val: int = 1
) -> tuple[list[int], list[int]]:
    """Deterministic train/val split of episode ids: ``(train_ids, val_ids)``, each sorted.

    ``episodes`` is a count (ids ``0..n-1``), a sequence of ids, or a dataset (its episode ids). With
    ``val_fraction=0`` the val list is empty; otherwise it holds ``max(min_val, round(val_fraction * n))``
    episodes, and at least one episode stays in train.
    """
    if isinstance(episodes, int):
        ids = list(range(episodes))
    elif isinstance(episodes, (list, tuple, range, np.ndarray, torch.Tensor)):
        ids = [int(i) for i in episodes]
    else:
        ids = episode_table(episodes)["episode"].tolist()
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if len(ids) < 2 and val_fraction > 0:
        raise ValueError(f"need at least 2 episodes to split off validation episodes, got {len(ids)}")
    n_val = 0 if val_fraction == 0 else min(len(ids) - 1, max(min_val, round(val_fraction * len(ids))))
    perm = torch.randperm(len(ids), generator=torch.Generator().manual_seed(seed)).tolist()
    val = sorted(ids[i] for i in perm[:n_val])
    train = sorted(ids[i] for i in perm[n_val:])
    return train, val


class WindowSampler:
    """Random training windows ``[B]`` from flat demonstrations (layout in the module docstring).

    Args:
        dataset: a ``DemoDataset`` or a flat TensorDict with ``episode``, ``step``, ``action``, the obs ``keys``
            and optionally ``is_terminal_obs`` (rows grouped by episode, steps 0.. ascending).
        n_obs_steps: ``To``, observation frames per window.
        horizon: ``Tp``, actions per window (``Tp >= To``).
        n_action_steps: ``Ta``, actions executed per chunk; sets ``pad_after = Ta - 1`` (default ``Tp - To + 1``,
            so every window's executed actions are real).
        keys: observation keys gathered into ``("obs", key)`` ``[B, To, ...]``.
        next_obs: also yield ``("next_obs", key)`` ``[B, ...]`` (``o_{t+1}``) and ``next_is_pad`` ``[B]``;
            ``True`` means the same keys as ``keys``, or give a sequence of keys.
        batch_size: ``B``.
        seed: seeds the window order (shuffled epochs without replacement); same seed -> same batches.
        device: where batches are produced.
        episodes: episode ids to draw windows from (e.g. the train part of :func:`split_episodes`).
        in_memory: copy the needed columns into one in-memory TensorDict on ``device`` (default: when it is
            under ``max_in_memory_bytes``); otherwise gather from the (memory-mapped) table and move batches.
    """

    def __init__(
        self,
        dataset: Any,
        n_obs_steps: int,
        horizon: int,
        keys: Sequence[NestedKey] = ("agent_pos", "point_cloud"),
        next_obs: bool | Sequence[NestedKey] = True,
        batch_size: int = 256,
        seed: int = 0,
        device: torch.device | str = "cpu",
        n_action_steps: int | None = None,
        episodes: Sequence[int] | None = None,
        action_key: NestedKey = "action",
        in_memory: bool | None = None,
        max_in_memory_bytes: int = 8 << 30,
    ):
        if n_action_steps is None:
            n_action_steps = horizon - n_obs_steps + 1
        check_timeline(horizon, n_obs_steps, n_action_steps)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        table = _as_table(dataset)
        self.obs_keys = [k for k in keys]
        if next_obs is True:
            self.next_keys = list(self.obs_keys)
        elif next_obs is False or next_obs is None:
            self.next_keys = []
        else:
            self.next_keys = list(next_obs)
        self.action_key = action_key
        present = set(table.keys(include_nested=True, leaves_only=True))
        for key in {*map(_key_tuple, self.obs_keys + self.next_keys), _key_tuple(action_key)}:
            if key not in {_key_tuple(k) for k in present}:
                raise KeyError(
                    f"key {key} is not in the demonstrations; available: {sorted(map(str, present))}"
                )

        self.n_obs_steps, self.horizon, self.n_action_steps = n_obs_steps, horizon, n_action_steps
        self.batch_size = batch_size
        self.device = torch.device(device)

        layout = episode_table(table)
        if episodes is not None:
            wanted = torch.as_tensor(list(episodes), dtype=torch.int64)
            missing = set(wanted.tolist()) - set(layout["episode"].tolist())
            if missing:
                raise KeyError(f"episodes {sorted(missing)} are not in the demonstrations")
            keep = torch.isin(layout["episode"], wanted)
            layout = {k: v[keep] for k, v in layout.items()}
        self.layout = layout
        self._build_windows()

        columns = sorted({_key_tuple(k) for k in self.obs_keys + self.next_keys + [action_key]})
        subset = table.select(*columns)
        nbytes = sum(v.numel() * v.element_size() for v in subset.values(True, True))
        if in_memory is None:
            in_memory = nbytes <= max_in_memory_bytes
        self.in_memory = bool(in_memory)
        # One contiguous tensor per column; index_select on these is the whole gather cost.
        self._columns = {c: _column(subset.get(c), self.device if self.in_memory else None) for c in columns}
        self._generator = torch.Generator().manual_seed(int(seed))
        self._order = torch.empty(0, dtype=torch.int64)
        self._cursor = 0

    # ------------------------------------------------------------------ windows
    def _build_windows(self) -> None:
        To, Tp, Ta = self.n_obs_steps, self.horizon, self.n_action_steps
        first, L, has_term = self.layout["first_row"], self.layout["num_actions"], self.layout["has_terminal"]
        lo = -(To - 1)
        hi = torch.minimum(L - Tp + Ta - 1, L - To)
        counts = torch.clamp(hi - lo + 1, min=0)
        if int(counts.sum()) == 0:
            raise ValueError("no valid window: no episode has an action (only terminal-observation rows)")
        ep = torch.repeat_interleave(torch.arange(len(L)), counts)
        offset = torch.arange(int(counts.sum())) - torch.repeat_interleave(
            torch.cumsum(counts, 0) - counts, counts
        )
        #: per window: start step s, episode's first row, number of actions L, whether o_L is stored
        self._start = lo + offset
        self._first = first[ep]
        self._length = L[ep]
        self._has_terminal = has_term[ep]
        self._episode = self.layout["episode"][ep]

    @property
    def num_windows(self) -> int:
        return int(self._start.numel())

    def window_rows(self, windows: torch.Tensor) -> dict[str, torch.Tensor]:
        """Row indices and pad masks for window ids ``[B]``: ``obs [B,To]``, ``action [B,Tp]``,
        ``action_is_pad [B,Tp]``, ``next [B]``, ``next_is_pad [B]``, ``step [B]`` (current step t)."""
        s = self._start[windows].unsqueeze(-1)
        first = self._first[windows].unsqueeze(-1)
        L = self._length[windows].unsqueeze(-1)
        obs_steps = s + torch.arange(self.n_obs_steps)
        act_steps = s + torch.arange(self.horizon)
        t = s[:, 0] + self.n_obs_steps - 1
        last_obs = L[:, 0] - 1 + self._has_terminal[windows].to(torch.int64)
        next_step = torch.minimum(t + 1, last_obs)
        return {
            "obs": first
            + obs_steps.clamp(min=0),  # t <= L-1 by construction, so only the start needs clamping
            "action": first + act_steps.clamp(0, None).minimum(L - 1),
            "action_is_pad": (act_steps < 0) | (act_steps > L - 1),
            "next": first[:, 0] + next_step,
            "next_is_pad": t + 1 > last_obs,
            "step": t,
        }

    # ------------------------------------------------------------------ batches
    def _gather(self, key: NestedKey, rows: torch.Tensor) -> torch.Tensor:
        column = self._columns[_key_tuple(key)]
        out = column.index_select(0, rows.reshape(-1).to(column.device))
        return out.reshape(*rows.shape, *column.shape[1:]).to(self.device, non_blocking=True)

    def batch(self, windows: torch.Tensor) -> TensorDict:
        """The batch TensorDict for window ids ``[B]`` (see the module docstring for its keys)."""
        rows = self.window_rows(windows)
        B = windows.numel()
        out = TensorDict(
            {
                "action": self._gather(self.action_key, rows["action"]),
                "action_is_pad": rows["action_is_pad"].to(self.device),
                "episode": self._episode[windows].to(self.device),
                "step": rows["step"].to(self.device),
            },
            batch_size=[B],
            device=self.device,
        )
        for key in self.obs_keys:
            out.set(("obs", *_key_tuple(key)), self._gather(key, rows["obs"]))
        if self.next_keys:
            for key in self.next_keys:
                out.set(("next_obs", *_key_tuple(key)), self._gather(key, rows["next"]))
            out.set("next_is_pad", rows["next_is_pad"].to(self.device))
        return out

    def _next_windows(self, n: int) -> torch.Tensor:
        parts, need = [], n
        while need > 0:
            if self._cursor >= self._order.numel():
                self._order = torch.randperm(self.num_windows, generator=self._generator)
                self._cursor = 0
            take = self._order[self._cursor : self._cursor + need]
            self._cursor += take.numel()
            parts.append(take)
            need -= take.numel()
        return torch.cat(parts)

    def sample(self, batch_size: int | None = None) -> TensorDict:
        """Next batch from an endless stream of shuffled epochs (continues across epoch boundaries)."""
        return self.batch(self._next_windows(batch_size or self.batch_size))


def _key_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


def _column(tensor: torch.Tensor, device: torch.device | None) -> torch.Tensor:
    """A plain tensor for one column: copied into memory on ``device``, or left memory-mapped (``None``)."""
    plain = tensor.as_subclass(torch.Tensor)  # drop MemoryMappedTensor's subclass overhead on every op
    if device is None:
        return plain
    return plain.to(device, copy=True).contiguous()
