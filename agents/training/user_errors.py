"""Errors the user can fix (a bad flag, a wrong run dir, a damaged file), and the recipes' command-line wrapper.

A recipe ends with ``if __name__ == "__main__": run_cli(main)``. Called that way, a :class:`UserError` (or an
unknown task name from ``envs.tasks``, or a damaged cache folder from ``envs.cache_files``) is printed as one ``error: ...`` line on stderr and the process exits with
status 2, like a bad flag does; a :class:`RunFailure` (something outside the program stopped the run: a full disk,
a killed worker process) is one line too, with status 1; Ctrl-C exits with status 130 after the trainer said what it
saved. Everything else is a bug and keeps its traceback. Called from Python (``main(argv)``), the exceptions
propagate unchanged.
"""
from __future__ import annotations

import errno
import sys
from collections.abc import Callable, Sequence
from typing import Any

from common.run_failure import RunFailure  # defined below envs and agents, so both raise it

__all__ = ["ConfigError", "MissingInputError", "RunFailure", "UserError", "is_disk_full", "is_run_failure",
           "is_user_error", "run_cli"]


class UserError(Exception):
    """A bad input the user can fix; its message says what is wrong and what to do."""


class ConfigError(UserError, ValueError):
    """A config value or combination that cannot work (unknown preset, no CUDA device, ...)."""


class MissingInputError(UserError, FileNotFoundError):
    """A file or folder named by the config does not exist."""


def is_disk_full(err: BaseException) -> bool:
    """True for an ``OSError`` of a full disk or an exhausted quota."""
    return isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)


def is_run_failure(err: BaseException) -> bool:
    """True for :class:`RunFailure` and a disk-full ``OSError`` (the caches raise those with a clear message)."""
    return isinstance(err, RunFailure) or is_disk_full(err)


def is_user_error(err: BaseException) -> bool:
    """True for :class:`UserError`, the env registry's unknown-task error and a damaged or incomplete cache."""
    from envs.cache_files import CacheError
    from envs.tasks import UnknownTaskError

    return isinstance(err, (UserError, UnknownTaskError, CacheError))


def _one_line(err: BaseException) -> str:
    text = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(str(text).split())


def run_cli(main: Callable[..., Any], argv: Sequence[str] | None = None) -> Any:
    """Run a recipe's ``main(argv)``; user errors -> one stderr line and exit 2, run failures -> one line and exit 1,
    Ctrl-C -> exit 130."""
    try:
        return main(argv)
    except KeyboardInterrupt:
        print("[rl4d] interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as err:
        if not (is_user_error(err) or is_run_failure(err)):
            raise
        print(f"error: {_one_line(err)}", file=sys.stderr)
        raise SystemExit(2 if is_user_error(err) else 1) from None
