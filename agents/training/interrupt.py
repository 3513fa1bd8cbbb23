"""Ctrl-C that leaves a resumable run: a training step in progress finishes before the interrupt takes effect.

The trainer wraps each optimiser step and each checkpoint write in :meth:`StepBoundaryInterrupt.step`. A first
Ctrl-C inside such a block is deferred to its end, so the state the trainer then saves is that of a whole number
of steps (a resume stays bitwise equal to an uninterrupted run); a Ctrl-C anywhere else (evaluation, logging)
stops at once, since no training state changes there; a second Ctrl-C inside a block stops at once too, and
``torn`` says the state may be mid-step (nothing may be saved then).
"""
from __future__ import annotations

import contextlib
import shlex
import signal
import sys
import threading
from collections.abc import Iterator, Sequence

__all__ = ["StepBoundaryInterrupt", "TrainingInterrupted", "resume_command"]


class TrainingInterrupted(KeyboardInterrupt):
    """Training stopped by Ctrl-C; the message says what was saved and how to resume."""


class StepBoundaryInterrupt:
    """SIGINT handler for the duration of a ``with`` block (main thread only; a no-op elsewhere)."""

    def __init__(self) -> None:
        self.pending = False
        self.torn = False
        self._in_step = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def _on_sigint(self, signum, frame) -> None:
        if self._in_step and not self.pending:
            self.pending = True
            print("\n[rl4d] Ctrl-C: finishing the current step, then saving a checkpoint (Ctrl-C again to stop now)",
                  file=sys.stderr, flush=True)
            return
        self.torn = self._in_step
        raise KeyboardInterrupt

    @contextlib.contextmanager
    def step(self) -> Iterator[None]:
        """A block that a first Ctrl-C does not cut short; the deferred interrupt is raised at its end."""
        self._in_step = True
        try:
            yield
        finally:
            self._in_step = False
        if self.pending:
            raise KeyboardInterrupt


def resume_command(argv: Sequence[str] | None = None) -> str:
    """The command line that continues this run: ``python <argv> --resume`` (without ``--overwrite``)."""
    args = list(sys.argv if argv is None else argv)
    kept, i = [], 0
    while i < len(args):
        if args[i] in ("--train.overwrite", "--train.resume"):
            i += 2
            continue
        if args[i] not in ("--overwrite", "--resume") and not args[i].startswith(("--train.overwrite=",
                                                                                   "--train.resume=")):
            kept.append(args[i])
        i += 1
    return shlex.join(["python", *kept, "--resume"])
