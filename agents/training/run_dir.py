"""One process per run directory, and one run per run directory.

:func:`claim_run_dir` is what an entry point (``run_imitation``, the pretraining recipe) enters before it writes
anything into its run dir:

* it takes an exclusive ``fcntl.flock`` on ``<run_dir>/.lock``. The kernel drops the lock when the process ends
  in any way (kill -9 included), so a lock left by a dead process is never in force; the file only names the
  last holder, and a non-empty file found unlocked is reported as a stale lock taken over;
* a fresh run (no ``--resume``) needs an empty run dir; ``--overwrite`` first moves the old run aside to the
  hidden sibling ``.<name>.old-<timestamp>`` (kept, never mixed; hidden so ``seed*`` globs of the results table
  do not pick it up);
* ``--resume`` needs a checkpoint whose agent and config match, checked before anything is written, so a refused
  resume leaves the run's ``config.json``, metrics and wandb record as they were;
* when it fails before the run wrote anything, a run dir it created is removed again.

The lock is re-entrant within a process (:func:`hold_run_dir_lock`): the trainer takes it too, for callers that
use it without an entry point, and that is a no-op under a claim.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from agents.training.user_errors import UserError

__all__ = ["LOCK_FILE", "RunDirBusyError", "RunDirError", "claim_run_dir", "hold_run_dir_lock"]

LOCK_FILE = ".lock"
_HELD: dict[str, int] = {}  # realpath of a run dir -> fd of its lock file, for the locks this process holds


class RunDirError(UserError, ValueError):
    """The run dir cannot be used as asked (it holds another run, or --resume/--overwrite do not fit)."""


class RunDirBusyError(RunDirError):
    """Another live process holds the run dir's lock."""


def _acquire(run_dir: Path) -> int:
    fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown process"
        os.close(fd)
        raise RunDirBusyError(f"{run_dir} is in use by another run ({holder}); wait for it to end or choose "
                              "another --run_dir") from None
    previous = os.pread(fd, 200, 0).decode(errors="replace").strip()
    if previous:  # a holder that ended without releasing (killed): its lock died with it
        print(f"[rl4d] {run_dir}: stale lock of a process that is gone ({previous}); taking over", file=sys.stderr)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
              .encode(), 0)
    return fd


def _release(fd: int) -> None:
    os.ftruncate(fd, 0)  # an empty lock file = released cleanly
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


@contextlib.contextmanager
def hold_run_dir_lock(run_dir: str | Path) -> Iterator[None]:
    """Hold ``<run_dir>/.lock`` (creating ``run_dir``) for the block; :class:`RunDirBusyError` when another
    process holds it. Re-entrant: a lock this process already holds is simply kept."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    key = os.path.realpath(run_dir)
    if key in _HELD:
        yield
        return
    _HELD[key] = _acquire(run_dir)
    try:
        yield
    finally:
        _release(_HELD.pop(key))


def _run_files(run_dir: Path) -> list[str]:
    return sorted(p.name for p in run_dir.iterdir() if p.name != LOCK_FILE) if run_dir.is_dir() else []


def _move_aside(run_dir: Path) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    old = run_dir.with_name(f".{run_dir.name}.old-{stamp}")
    n = 1
    while old.exists():
        n += 1
        old = run_dir.with_name(f".{run_dir.name}.old-{stamp}-{n}")
    os.rename(run_dir, old)
    (old / LOCK_FILE).unlink(missing_ok=True)
    print(f"[rl4d] --overwrite: moved the old run in {run_dir} to {old}", file=sys.stderr)
    return old


@contextlib.contextmanager
def claim_run_dir(run_dir: str | Path, *, agent: str, config: Any = None, resume: bool = False,
                  overwrite: bool = False) -> Iterator[Path]:
    """Lock ``run_dir`` for this run and check it fits the request (module docstring); yields the run dir.

    Raises :class:`RunDirError` (non-empty dir without --resume/--overwrite, or both flags),
    :class:`RunDirBusyError`, ``NoCheckpointError`` or ``CheckpointMismatchError`` before anything is written.
    """
    from agents.training.checkpoint import CheckpointManager

    run_dir = Path(run_dir)
    if resume and overwrite:
        raise RunDirError("--resume continues the run in the run dir and --overwrite moves it aside: give one")
    created = not run_dir.exists()
    try:
        with contextlib.ExitStack() as stack:
            stack.enter_context(hold_run_dir_lock(run_dir))
            existing = _run_files(run_dir)
            if resume:
                CheckpointManager(run_dir / "checkpoints", agent=agent, config=config).verify_newest()
            elif existing and not overwrite:
                shown = ", ".join(existing[:4]) + (", ..." if len(existing) > 4 else "")
                raise RunDirError(f"{run_dir} already holds a run ({shown}); continue it with --resume, move it "
                                  "aside with --overwrite, or choose another --run_dir")
            elif existing:
                _move_aside(run_dir)  # under the old run's lock, which moves with it
                stack.close()
                created = True
                stack.enter_context(hold_run_dir_lock(run_dir))
            yield run_dir
    except BaseException:
        if created and run_dir.is_dir() and not _run_files(run_dir):
            shutil.rmtree(run_dir, ignore_errors=True)  # nothing of this run was written: leave nothing behind
        raise
