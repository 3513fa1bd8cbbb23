"""Data-parallel training under ``torchrun``: the process group, who does what, and how ranks share a step.

``torchrun --nproc_per_node N recipes/<recipe>.py ...`` starts N copies of a recipe; each finds ``RANK``,
``LOCAL_RANK`` and ``WORLD_SIZE`` in its environment and :func:`init_distributed` joins them into one process group
(gloo on CPU, nccl on CUDA, one GPU per process: ``cuda:LOCAL_RANK``). Without those variables every function here
is a no-op for a single process, so a run without torchrun is exactly the one-process run.

The rules every rank follows (``docs/scaling.md``):

* **batch**: ``train.batch_size`` is the *global* batch. Each step's batch is drawn from ``(seed, step)`` alone
  (``StepSeededBatches``), whatever the world size W, and rank r trains on rows ``[r B/W, (r+1) B/W)`` of it
  (:func:`rank_share`; B must be divisible by W). DDP averages the ranks' gradients, so one update equals a
  one-process update on the same B windows (up to float summation order), and the learning rate needs no scaling.
* **randomness**: rank 0 keeps the run's RNG stream (seeded, checkpointed and restored as in one process); rank
  r > 0 re-seeds python/numpy/torch at every step from ``(seed, rank, step)`` (:func:`rank_step_seed`), so its
  diffusion noise and dropout differ from rank 0's and need no checkpoint: a resume continues them at any world
  size.
* **I/O**: only rank 0 (:func:`is_main`) takes the run dir lock and writes checkpoints, ``metrics.jsonl``,
  ``evals.jsonl``, wandb, videos and pictures; the other ranks log through :class:`NullLogger`.
* **failure**: the process group has a timeout (``train.dist_timeout_s``), so a rank left waiting for a dead or hung
  peer raises instead of hanging; under torchrun a rank that exits makes torchrun stop the others.
"""
from __future__ import annotations

import atexit
import contextlib
import datetime
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agents.training.user_errors import ConfigError

__all__ = ["NullLogger", "all_mean", "barrier", "collective_failure", "ddp_loss", "gather_objects",
           "init_distributed", "is_main", "launched_by_torchrun", "main_first", "rank", "rank_device", "rank_share",
           "rank_step_seed", "world_size"]

_TORCHRUN_VARS = ("RANK", "LOCAL_RANK", "WORLD_SIZE")


def launched_by_torchrun() -> bool:
    """True when torchrun (or another launcher setting ``RANK``/``LOCAL_RANK``/``WORLD_SIZE``) started us."""
    return all(v in os.environ for v in _TORCHRUN_VARS)


def _initialized() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def rank() -> int:
    """This process's global rank (0 without a process group)."""
    return torch.distributed.get_rank() if _initialized() else 0


def world_size() -> int:
    """Number of processes in the group (1 without a process group)."""
    return torch.distributed.get_world_size() if _initialized() else 1


def is_main() -> bool:
    """True on rank 0, the only rank that writes files."""
    return rank() == 0


def rank_device(device: torch.device) -> torch.device:
    """``cuda`` -> ``cuda:LOCAL_RANK`` under torchrun (one GPU per process); other devices unchanged."""
    if device.type == "cuda" and device.index is None and launched_by_torchrun():
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device


def init_distributed(device: torch.device, timeout_s: float = 1800.0) -> torch.device:
    """Join torchrun's process group once (gloo for CPU, nccl for CUDA) and return this rank's device.

    A no-op returning ``device`` when not launched by torchrun or when the group exists already. ``timeout_s``
    bounds every collective: a rank waiting longer for its peers (one died or hangs) raises.
    """
    device = rank_device(device)
    if not launched_by_torchrun() or _initialized():
        return device
    if device.type == "cuda":
        if int(os.environ["LOCAL_RANK"]) >= torch.cuda.device_count():
            raise ConfigError(f"LOCAL_RANK {os.environ['LOCAL_RANK']} but only {torch.cuda.device_count()} CUDA "
                              "device(s): use --nproc_per_node <= the GPU count")
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    kwargs = {"device_id": device} if backend == "nccl" else {}
    torch.distributed.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s), **kwargs)
    atexit.register(_destroy)
    return device


def _destroy() -> None:
    if _initialized():
        torch.distributed.destroy_process_group()


def rank_share(n: int) -> slice:
    """The rows of a global batch of ``n`` this rank trains on: ``[r n/W, (r+1) n/W)``."""
    w = world_size()
    if n % w:
        raise ConfigError(f"train.batch_size ({n}) is the global batch and must be divisible by the number of "
                          f"processes ({w}); choose a multiple of {w}")
    per = n // w
    return slice(rank() * per, (rank() + 1) * per)


def rank_step_seed(seed: int, step: int) -> int:
    """The seed rank r > 0 re-seeds its RNGs with before step ``step``: a well-mixed function of (seed, r, step)."""
    return int(np.random.SeedSequence([int(seed), rank(), int(step)]).generate_state(1, dtype=np.uint32)[0])


def all_mean(t: torch.Tensor) -> torch.Tensor:
    """Mean of ``t`` over the ranks (``t`` itself for one process); gloo has no AVG, so a SUM divided by W."""
    if world_size() == 1:
        return t
    t = t.clone()
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.SUM)
    return t / world_size()


def gather_objects(obj: Any) -> list[Any]:
    """Every rank's ``obj`` (picklable), in rank order, on every rank; ``[obj]`` for one process."""
    if world_size() == 1:
        return [obj]
    out: list[Any] = [None] * world_size()
    torch.distributed.all_gather_object(out, obj)
    return out


def barrier() -> None:
    if world_size() > 1:
        torch.distributed.barrier()


@contextlib.contextmanager
def main_first() -> Iterator[None]:
    """Rank 0 runs the block first (e.g. collects and caches the demos); the others wait, then run it (reading the
    cache). Only as long as the process-group timeout allows: collect large demo sets once before torchrun."""
    if not is_main():
        barrier()
    yield
    if is_main():
        barrier()


_PEER_LOST = ("timed out", "timeout", "connection closed", "connection reset", "broken pipe", "nccl")


def collective_failure(err: BaseException) -> str | None:
    """One line explaining a collective that failed because a peer is gone or stuck, or None for other errors
    (and always None in one process)."""
    if world_size() == 1 or not isinstance(err, RuntimeError):
        return None
    text = " ".join(str(err).split())
    if not (isinstance(err, torch.distributed.DistError) or any(s in text.lower() for s in _PEER_LOST)):
        return None
    return (f"waiting for the other processes failed ({type(err).__name__}: {text[:200]}); another rank died or "
            f"hung (its own error is above), or it took longer than train.dist_timeout_s. The newest checkpoint "
            f"is intact: continue with --resume")


class _MappingLoss(nn.Module):
    """``loss_module(batch)`` as a plain ``dict`` of tensors, which DDP can search for the tensors of its graph
    (it does not look inside a TensorDict)."""

    def __init__(self, loss_module: nn.Module) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        out = self.loss_module(batch)
        return {k: out[k] for k in out.keys()}


def ddp_loss(loss_module: nn.Module, device: torch.device, find_unused_parameters: bool) -> nn.Module:
    """``loss_module`` wrapped in ``DistributedDataParallel`` (gradients averaged over the ranks in backward;
    rank 0's parameters and buffers broadcast at the start). Returns a dict of the loss module's entries.

    ``find_unused_parameters`` is needed when a step may leave trainable parameters out of the graph (e.g. an
    auxiliary world-model loss skipped before its start step); it costs a graph traversal per step.
    """
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(_MappingLoss(loss_module), device_ids=ids,
                                   find_unused_parameters=find_unused_parameters)


class NullLogger:
    """What ranks > 0 log through: the :class:`~agents.training.logger.RunLogger` interface, writing nothing."""

    def __init__(self, run_dir: str | Path | None = None, *args: Any, **kwargs: Any) -> None:
        self.run_dir = Path(run_dir) if run_dir is not None else None

    def log(self, metrics: Mapping[str, Any], step: int) -> None:
        pass

    def log_video(self, path: str | Path, step: int, key: str = "eval/video", fps: int = 20) -> None:
        pass

    def drop_records_after(self, step: int) -> int:
        return 0

    def close(self) -> None:
        pass

    def __enter__(self) -> NullLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        pass
