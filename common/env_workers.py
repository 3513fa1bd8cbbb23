"""Which ``ParallelEnv`` worker processes died or hung, for an error that names them instead of TorchRL's bare one.

A worker killed mid-episode (out of memory, ``kill -9``, a simulator segfault) makes TorchRL raise
``RuntimeError("Cannot proceed, worker 1 dead.")`` (or, racing its own clean-up, a ``ValueError`` about closing a
running process) after it shut the other workers down, closed their process objects and forgot its worker list.
:func:`worker_processes` notes each worker's pid and process handle while the env runs (the handle keeps the exit
status after TorchRL closed the process object); after a failure, :func:`dead_worker_error` turns them into an
:class:`EnvWorkerDied` (a ``RunFailure``: not a bug in the program, so one line from a recipe) saying which worker,
its pid and the signal or exit status.

A worker that hangs (alive but stuck in a step) would block TorchRL for ``BATCHED_PIPE_TIMEOUT`` (10000 s by
default). That setting is read from the environment by every process, and the workers use it as their idle timeout
between commands too, so lowering it process-wide would end workers left idle while training runs.
:class:`WatchedParallelEnv` lowers only the parent's own copy (after its workers started, so slow env construction
keeps TorchRL's limit) and turns the timeout into an :class:`EnvWorkerHung` naming the worker and pid; it kills the
hung workers first, so closing the env does not wait on them. A worker that cannot build its env (it printed its
traceback) makes TorchRL raise a bare ``RuntimeError`` while starting the workers; :class:`WatchedParallelEnv` turns
it into one :class:`EnvWorkerDied` line.

Used by ``agents.evaluation`` and ``envs.parallel_demos``; it needs TorchRL (``common``'s other modules do not).
"""
from __future__ import annotations

import signal
import time
from collections.abc import Sequence
from typing import Any

from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv

from common.run_failure import RunFailure

__all__ = ["EnvWorkerDied", "EnvWorkerHung", "WatchedParallelEnv", "dead_worker_error", "worker_processes"]


class EnvWorkerDied(RunFailure):
    """A worker process of a parallel env died; the message names it (index, pid, signal or exit status)."""


class EnvWorkerHung(RunFailure):
    """A worker process of a parallel env did not finish a reset or step in time; the message names it (index,
    pid, the time waited) and says it was killed."""


class WatchedParallelEnv(ParallelEnv):
    """A ``ParallelEnv`` that waits at most ``step_timeout_s`` for its workers at each reset and step, then kills
    the workers that did not answer and raises :class:`EnvWorkerHung` (TorchRL's own wait, with its limit set on
    this env only; see the module docstring)."""

    def __init__(self, *args, step_timeout_s: float, **kwargs) -> None:
        if not step_timeout_s > 0:
            raise ValueError(f"step_timeout_s must be > 0, got {step_timeout_s}")
        self.step_timeout_s = float(step_timeout_s)  # before TorchRL's __init__, which may start the workers
        super().__init__(*args, **kwargs)

    def _start_workers(self) -> None:
        try:
            super()._start_workers()  # sets BATCHED_PIPE_TIMEOUT from torchrl._utils; the metadata wait is over
        except Exception as err:  # TorchRL has shut the others down; the worker printed its traceback above
            lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()] or [repr(err)]
            said = lines[0] if len(lines) == 1 else f"{lines[0]} ... {lines[-1]}"
            raise EnvWorkerDied(f"an env worker could not build its env ({said}); its traceback is printed above") \
                from err
        self.BATCHED_PIPE_TIMEOUT = self.step_timeout_s

    def _wait_for_workers(self, workers_range) -> None:
        start = time.monotonic()
        try:
            super()._wait_for_workers(workers_range)
        except RuntimeError as err:
            if time.monotonic() - start < self.BATCHED_PIPE_TIMEOUT:
                raise  # a dead worker, not a timeout (TorchRL says so and shut the workers down)
            raise self._hung_error(list(workers_range)) from err

    def _hung_error(self, waited_for: list[int]) -> EnvWorkerHung:
        """Kill the workers of ``waited_for`` that did not signal their step done (all of them when TorchRL's
        shared done flags are not in use) and name them."""
        flags, slots = getattr(self, "_shm_done_flags", None), getattr(self, "_worker_indices", None)
        if self._use_buffers and flags is not None and slots is not None:
            hung = [i for i in waited_for if not flags[slots[i]]] or waited_for
        else:
            hung = waited_for
        names = []
        for i in hung:
            process = self._workers[i]
            names.append(f"worker {i} (pid {process.pid})")
            if process.is_alive():
                process.kill()
        self._timeout = min(self._timeout, 1.0)  # TorchRL's shutdown grace: it would wait it out for the dead
        return EnvWorkerHung(f"env {', '.join(names)} did not answer within {self.BATCHED_PIPE_TIMEOUT:g} s "
                             f"and {'was' if len(hung) == 1 else 'were'} killed")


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


def dead_worker_error(workers: Sequence[tuple[int, Any]], what: str,
                      grace_s: float = 2.0) -> EnvWorkerDied | None:
    """An :class:`EnvWorkerDied` for the workers (from :func:`worker_processes`) that ended abnormally, or None when
    none did within ``grace_s`` (the failure was something else). Workers TorchRL terminated itself after the first
    death (SIGTERM) are named only when no other one is.

    The grace: a killed worker's pipe closes a moment before its exit status can be read (the kernel closes its
    files first), so the parent's ``ConnectionResetError`` may come while it still looks alive."""
    deadline = time.monotonic() + grace_s
    while True:
        ended = [(i, pid, code) for i, (pid, popen) in enumerate(workers) if (code := popen.poll()) not in (None, 0)]
        if ended or not workers or time.monotonic() >= deadline:
            break
        time.sleep(0.02)
    first = [w for w in ended if w[2] != -signal.SIGTERM] or ended
    if not first:
        return None
    return EnvWorkerDied(f"{what} stopped: env " + ", ".join(f"worker {i} (pid {pid}) {_how(code)}"
                                                               for i, pid, code in first))
