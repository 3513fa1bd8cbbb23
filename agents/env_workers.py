"""The parallel-env worker watchdog, kept importable here; it lives in ``common.env_workers`` (shared with
``envs.parallel_demos``)."""

from common.env_workers import (
    EnvWorkerDied,
    EnvWorkerHung,
    WatchedParallelEnv,
    dead_worker_error,
    worker_processes,
)

__all__ = ["EnvWorkerDied", "EnvWorkerHung", "WatchedParallelEnv", "dead_worker_error", "worker_processes"]
