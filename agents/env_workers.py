"""Which ``ParallelEnv`` worker processes died, for an error that names them instead of TorchRL's bare one.

A worker killed mid-episode (out of memory, ``kill -9``, a simulator segfault) makes TorchRL raise
``RuntimeError("Cannot proceed, worker 1 dead.")`` (or, racing its own clean-up, a ``ValueError`` about closing a
running process) after it shut the other workers down, closed their process objects and forgot its worker list.
:func:`worker_processes` notes each worker's pid and process handle while the env runs (the handle keeps the exit
status after TorchRL closed the process object); after a failure, :func:`dead_worker_error` turns them into an
:class:`EnvWorkerDied` (a ``RunFailure``: not a bug in the program, so one line from a recipe) saying which worker,
its pid and the signal or exit status.
"""
from __future__ import annotations

import signal
from collections.abc import Sequence
from typing import Any

from torchrl.envs import EnvBase, TransformedEnv

from agents.training.user_errors import RunFailure

__all__ = ["EnvWorkerDied", "dead_worker_error", "worker_processes"]


class EnvWorkerDied(RunFailure):
    """A worker process of a parallel env died; the message names it (index, pid, signal or exit status)."""


def worker_processes(env: EnvBase) -> list[tuple[int, Any]]:
    """``(pid, process handle)`` of each worker of a started ``ParallelEnv`` (under any ``TransformedEnv`` layers);
    [] for other envs. The handle (``multiprocessing``'s ``Popen``) outlives ``Process.close()``."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return [(p.pid, p._popen) for p in getattr(env, "_workers", None) or [] if getattr(p, "_popen", None)]


def _how(exitcode: int) -> str:
    if exitcode < 0:
        try:
            return f"was killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"was killed by signal {-exitcode}"
    return f"exited with status {exitcode}"


def dead_worker_error(workers: Sequence[tuple[int, Any]], what: str) -> EnvWorkerDied | None:
    """An :class:`EnvWorkerDied` for the workers (from :func:`worker_processes`) that ended abnormally, or None when
    none did (the failure was something else). Workers TorchRL terminated itself after the first death (SIGTERM)
    are named only when no other one is."""
    ended = [(i, pid, code) for i, (pid, popen) in enumerate(workers) if (code := popen.poll()) not in (None, 0)]
    first = [w for w in ended if w[2] != -signal.SIGTERM] or ended
    if not first:
        return None
    return EnvWorkerDied(f"{what} stopped: env " + ", ".join(f"worker {i} (pid {pid}) {_how(code)}"
                                                               for i, pid, code in first))
