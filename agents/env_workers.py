"""Which ``ParallelEnv`` worker processes died, for an error that names them instead of TorchRL's bare one.

A worker killed mid-episode (out of memory, ``kill -9``, a simulator segfault) makes TorchRL raise
``RuntimeError("Cannot proceed, worker 1 dead.")`` after it shut the other workers down, and forget its worker
list. :func:`worker_processes` takes that list while the env runs; after a failure, :func:`dead_worker_error`
turns it into an :class:`EnvWorkerDied` (a ``RunFailure``: not a bug in the program, so one line from a recipe)
saying which worker, its pid and the signal or exit status.
"""
from __future__ import annotations

import signal
from collections.abc import Sequence
from multiprocessing.process import BaseProcess

from torchrl.envs import EnvBase, TransformedEnv

from agents.training.user_errors import RunFailure

__all__ = ["EnvWorkerDied", "dead_worker_error", "worker_processes"]


class EnvWorkerDied(RunFailure):
    """A worker process of a parallel env died; the message names it (index, pid, signal or exit status)."""


def worker_processes(env: EnvBase) -> list[BaseProcess]:
    """The worker processes of a started ``ParallelEnv`` (under any ``TransformedEnv`` layers); [] otherwise."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return list(getattr(env, "_workers", None) or [])


def _how(exitcode: int) -> str:
    if exitcode < 0:
        try:
            return f"was killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"was killed by signal {-exitcode}"
    return f"exited with status {exitcode}"


def dead_worker_error(workers: Sequence[BaseProcess], what: str, err: BaseException) -> EnvWorkerDied | None:
    """An :class:`EnvWorkerDied` for the workers that ended abnormally, or None when none did (``err`` is then
    another failure). Workers TorchRL terminated itself after the first death (SIGTERM) are named only when no
    other one is."""
    ended = [(i, p) for i, p in enumerate(workers) if p.exitcode not in (None, 0)]
    first = [(i, p) for i, p in ended if p.exitcode != -signal.SIGTERM] or ended
    if not first:
        return None
    names = ", ".join(f"worker {i} (pid {p.pid}) {_how(p.exitcode)}" for i, p in first)
    return EnvWorkerDied(f"{what} stopped: env {names} ({type(err).__name__}: {' '.join(str(err).split())})")
