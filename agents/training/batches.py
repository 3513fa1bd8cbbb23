"""The batch-source protocol the trainer reads, and a ready-made resumable source.

Protocol (what ``Trainer(batches=...)`` accepts)::

    class BatchSource(Protocol):
        def __iter__(self) -> Iterator[TensorDictBase]   # infinite, or one epoch (the trainer re-iterates)
        def state_dict(self) -> dict                     # optional, see below
        def load_state_dict(self, state: dict) -> None   # optional
        def __len__(self) -> int                         # optional: batches per epoch (needed for train.epochs)

Resumability. A run killed and resumed replays exactly the batches an uninterrupted run would see only if the
source can say where it is. ``state_dict()`` must describe the position *after the last batch that was yielded*
(not prefetched), using only tensors, numbers, strings, lists and dicts (it is stored in ``state.pt`` and read
with ``torch.load(weights_only=True)``); after ``load_state_dict(state)`` the next ``iter(source)`` must continue
from that position. A source without these methods still trains, but a resumed run logs a warning and sees
different batches.

The simplest way to satisfy it is to make batch ``i`` a pure function of ``(seed, i)``: :class:`StepSeededBatches`
wraps any ``sample(generator) -> TensorDict`` function that draws all its randomness from the given
``torch.Generator``. Its state is just the index of the next batch. With the window sampler: draw window ids from
the generator and call ``sampler.batch(ids)``, as ``agents.imitation`` does.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch

__all__ = ["StepSeededBatches", "batch_generator"]


def batch_generator(seed: int, index: int, device: str | torch.device = "cpu") -> torch.Generator:
    """A ``torch.Generator`` seeded from ``(seed, index)`` through numpy's SeedSequence (well-mixed, stable)."""
    value = int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint64)[0])
    g = torch.Generator(device=device)
    g.manual_seed(value)
    return g


class StepSeededBatches:
    """Infinite (or ``length``-per-epoch) stream where batch ``i`` is ``sample_fn(batch_generator(seed, i))``.

    Args:
        sample_fn: draws one batch (TensorDict) using only the generator it is given for randomness.
        seed: base seed (the run's ``train.seed``).
        length: batches per epoch when the trainer counts epochs; None = infinite.
    """

    def __init__(self, sample_fn: Callable[[torch.Generator], Any], seed: int, length: int | None = None) -> None:
        self.sample_fn = sample_fn
        self.seed = int(seed)
        self.length = length
        self.index = 0

    def __iter__(self) -> Iterator[Any]:
        start = self.index
        while self.length is None or self.index - start < self.length:
            batch = self.sample_fn(batch_generator(self.seed, self.index))
            self.index += 1
            yield batch
            if self.length is not None and self.index % self.length == 0:
                return

    def __len__(self) -> int:
        if self.length is None:
            raise TypeError("StepSeededBatches without length is infinite; set length= to count epochs")
        return self.length

    def state_dict(self) -> dict:
        return {"index": self.index, "seed": self.seed}

    def load_state_dict(self, state: dict) -> None:
        if int(state["seed"]) != self.seed:
            raise ValueError(f"batch source state was saved with seed {state['seed']}, this source has {self.seed}")
        self.index = int(state["index"])
