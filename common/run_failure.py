"""``RunFailure``: the error class for "something outside the program stopped the run", shared by every layer.

Not a bug and not a bad input: a full disk, a killed or hung worker process. A recipe run through
``agents.training.user_errors.run_cli`` prints it as one ``error: ...`` line (exit status 1) instead of a
traceback. It lives here, below ``envs`` and ``agents``, so that both may raise it (e.g. ``common.env_workers``
for the evaluation's and the demo collection's worker processes).
"""

from __future__ import annotations

__all__ = ["RunFailure"]


class RunFailure(Exception):
    """Not a bug and not a bad input: something outside the program stopped the run (a full disk, a killed worker
    process). The message says what happened, what on disk is intact and how to go on."""
