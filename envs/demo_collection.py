"""``collect_demos``: roll a task's expert out with a TorchRL ``Collector``, keep the successful episodes and cache
them on disk as a :class:`envs.demo_dataset.DemoDataset` (layout and cache rules in ``envs/demos.py``).

The cache key (:func:`demo_config`, :func:`demo_cache_key`) hashes everything that changes the data; the episode
rows are written through a ``ReplayBuffer(LazyMemmapStorage)`` into a temporary folder that is renamed into place.
"""

from __future__ import annotations

import datetime
import importlib
import os
import sys
from collections.abc import Mapping
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded

from envs.cache_files import (
    STORAGE_DIR,
    MissingCacheFileError,
    cache_write,
    column_checksums,
    column_manifest,
    config_hash,
    publish_folder,
    remove_dead_temp_folders,
    temp_folder_for,
)
from envs.demo_dataset import EXECUTED_ACTION, FORMAT_VERSION, DemoDataset, _checksum, demo_cache_dir

__all__ = [
    "collect_demos",
    "default_action_noise",
    "demo_cache_key",
    "demo_config",
    "expert_version",
    "longest_success_run",
    "success_held_at",
]


def _canonical(obj: Any) -> Any:
    """JSON-able, order-independent form of configs (dataclasses such as ``CameraSpec``, arrays, tuples)."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__, **{k: _canonical(v) for k, v in asdict(obj).items()}}
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (np.ndarray, torch.Tensor)):
        return np.asarray(obj).round(7).tolist()
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ValueError(f"cannot put a {type(obj).__name__} into a demo cache key: {obj!r}")


def _expert_module_setting(task: str, name: str, default: Any) -> Any:
    """Attribute ``name`` of the module that registers the task's expert, looked up per task when it is a
    ``{task: value}`` mapping; ``default`` when the task has no expert or the module does not set it."""
    from envs.experts import base

    base._load_builtin_experts()
    factory = base._lookup(task)
    if factory is None:
        return None
    module = sys.modules.get(getattr(factory, "__module__", ""), None)
    value = getattr(module, name, default)
    return value.get(task, default) if isinstance(value, Mapping) else value


def expert_version(task: str) -> str:
    """``EXPERT_VERSION`` of the module that registers the task's expert (``"unversioned"`` if it has none).

    A module may version its experts one by one with a ``{task: version}`` mapping, so changing one controller
    does not invalidate the cached demos of the others."""
    version = _expert_module_setting(task, "EXPERT_VERSION", "unversioned")
    return "no-expert" if version is None else str(version)


def default_action_noise(task: str) -> float:
    """The DART execution-noise std the task's expert module recommends for its demos (``DEMO_ACTION_NOISE``;
    0 when it names none): the std at which that expert still succeeds reliably and its demos trained best."""
    noise = _expert_module_setting(task, "DEMO_ACTION_NOISE", 0.0)
    return 0.0 if noise is None else float(noise)


def demo_config(
    task: str,
    num_episodes: int,
    seed: int,
    env_kwargs: dict | None,
    min_success_steps: int,
    version: str,
    stop_after_success: bool = False,
    action_noise: float = 0.0,
) -> dict:
    """Everything that changes the collected data (hashed into the cache key; ``action_noise`` only when on, so
    the keys of noise-free collections stay what they were)."""
    noise = {"action_noise": float(action_noise)} if action_noise else {}
    return _canonical(
        {
            **noise,
            "task": task,
            "num_episodes": int(num_episodes),
            "seed": int(seed),
            "env_kwargs": dict(env_kwargs or {}),
            "min_success_steps": int(min_success_steps),
            "stop_after_success": bool(stop_after_success),
            "expert_version": version,
            "format_version": FORMAT_VERSION,
        }
    )


def demo_cache_key(config: dict) -> str:
    """16 hex digits of the SHA-256 of the canonical JSON of a :func:`demo_config`."""
    return config_hash(config)


def success_held_at(success: torch.Tensor, min_steps: int) -> int | None:
    """First index at which ``success`` (1-d bool) has been ``True`` for ``min_steps`` consecutive entries."""
    run = 0
    for i, flag in enumerate(success.reshape(-1).tolist()):
        run = run + 1 if flag else 0
        if run >= min_steps:
            return i
    return None


def longest_success_run(success: torch.Tensor) -> int:
    """Length of the longest run of consecutive ``True`` in a 1-d bool tensor."""
    best = run = 0
    for flag in success.reshape(-1).tolist():
        run = run + 1 if flag else 0
        best = max(best, run)
    return best


def _rl4d_version() -> str:
    try:
        from importlib.metadata import version

        return version("rl4d")
    except Exception:  # noqa: BLE001 - a source checkout without installed metadata
        return "unknown"


class _EpisodeSeedRecorder(TensorDictModuleBase):
    """Runs the expert and writes the simulator's current ``episode_seed`` (int64 ``[1]``) beside the action.

    ``spec`` (the expert's outputs and ``episode_seed``) keeps the ``Collector`` from calling it once outside the
    rollout, which would advance the expert's controller (see ``envs.experts.ExpertPolicy``)."""

    def __init__(self, expert):
        super().__init__()
        self.expert = expert
        self.in_keys = []
        self.out_keys = list(expert.out_keys) + ["episode_seed"]
        self.spec = expert.spec.clone()
        self.spec["episode_seed"] = Unbounded(shape=(1,), dtype=torch.int64)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.expert(tensordict)
        seed = torch.tensor([int(self.expert.sim.episode_seed)], dtype=torch.int64, device=tensordict.device)
        tensordict.set("episode_seed", seed.reshape(*tensordict.batch_size, 1))
        return tensordict


def _obs_keys(env) -> list:
    return [k for k in env.observation_spec.keys(True, True)]


def _episode_rows(traj: TensorDictBase, obs_keys: list, extra_keys: list, episode: int) -> TensorDict:
    """Flat rows ``[L + 1]`` of one collected trajectory ``[L]`` (layout in the module docstring)."""
    L = traj.shape[0]
    body = traj.select(*obs_keys, "action", *extra_keys).to("cpu")
    body.set("reward", traj.get(("next", "reward")).to("cpu", torch.float32))
    last = traj[-1].get("next").select(*obs_keys).to("cpu")
    for key in ("action", *extra_keys):
        last.set(key, torch.zeros_like(body.get(key)[0]))
    last.set("reward", torch.zeros(1, dtype=torch.float32))
    rows = torch.cat([body, last.unsqueeze(0)], 0)
    rows.set("episode", torch.full((L + 1,), episode, dtype=torch.int64))
    rows.set("step", torch.arange(L + 1, dtype=torch.int64))
    terminal = torch.zeros(L + 1, 1, dtype=torch.bool)
    terminal[-1] = True
    rows.set("is_terminal_obs", terminal)
    return rows


def _labelled_clean(rows: TensorDict) -> TensorDict:
    """Noisy collections: ``action`` <- the expert's clean action, the executed one kept for replay."""
    clean = ("expert", "clean_action")
    if clean in rows.keys(include_nested=True):
        rows.set(EXECUTED_ACTION, rows.get("action"))
        rows.set("action", rows.get(clean))
        rows.del_(clean)
    return rows


def _iter_episodes(collector):
    """Complete trajectories from a collector stream, in order: TorchRL's ``split_trajectories`` cuts each batch at
    its trajectory ids; the pieces of an episode that spans batches are joined."""
    from torchrl.collectors.utils import split_trajectories

    pending: list[TensorDictBase] = []
    for batch in collector:
        for padded in split_trajectories(batch, trajectory_key=("collector", "traj_ids")):
            pending.append(padded[padded.get(("collector", "mask"))].exclude(("collector", "mask")))
            if bool(pending[-1].get(("next", "done"))[-1].all()):
                yield torch.cat(pending, 0) if len(pending) > 1 else pending[0]
                pending = []


def _make_env(task: str, seed: int, env_kwargs: dict):
    envs_pkg = importlib.import_module("envs")
    return envs_pkg.make_env(task, seed=seed, **env_kwargs)


def collect_demos(
    task: str,
    num_episodes: int,
    seed: int = 0,
    env_kwargs: dict | None = None,
    cache_dir: str | os.PathLike | None = None,
    min_success_steps: int = 5,
    max_attempts: int | None = None,
    rebuild: bool = False,
    progress: bool = True,
    stop_after_success: bool = False,
    action_noise: float = 0.0,
    num_workers: int = 1,
    worker_timeout_s: float = 1800.0,
) -> DemoDataset:
    """Expert demonstrations for ``task``: ``num_episodes`` successful episodes, cached on disk.

    An episode is kept when its success flag stays on for at least ``min_success_steps`` consecutive steps
    (DP3 keeps episodes whose success held for several steps; a single-step success is often a fluke).
    At most ``max_attempts`` episodes (default: the expert's ``attempts_per_demo`` x ``num_episodes``, 3x for
    reliable experts) are tried; fewer successes raise
    ``RuntimeError`` saying how many succeeded. A cache folder with the same key is reused (after checking it);
    ``rebuild=True`` replaces it. Same arguments -> identical demos.

    Without a folder of that key, a cached set of the same episodes (every config field equal but the observations)
    spares the expert (``envs/demo_reuse.py``): one with more observations is returned as it is; one with fewer
    (DP3's point clouds when DP4 asks for RGB-D too) is replayed with ``env_kwargs`` from its episode seeds,
    checked against its cached columns (a mismatch: one warning, then the expert runs) and cached under the new key.

    With ``stop_after_success=True`` each stored episode ends at the step where its success has been held for
    ``min_success_steps`` steps (the rest of the env episode is dropped): several MetaWorld scripted policies
    succeed and then undo it before the episode's end (see docs/data.md), which is poor imitation data.

    With ``action_noise > 0`` the env executes the expert's action plus Gaussian noise of that std (DART, see
    ``envs.experts.ExpertPolicy``): ``action`` holds the expert's clean action (the label a policy learns) and
    ``("expert", "executed_action")`` what the env executed (what :meth:`DemoDataset.replay` plays).

    With ``num_workers > 1`` the attempts run in that many worker processes at once (``envs/parallel_demos.py``),
    attempt i from the episode seed the single process gives it, so the cached demos are the same bytes; the
    worker count is not part of the cache key. A worker that dies, or does not answer a reset or step within
    ``worker_timeout_s`` (the pen's rehearsing expert plans whole episodes in one step), stops the collection
    with a ``DemoWorkerError`` naming it, and nothing is cached.

    Args:
        task: task name (``"metaworld/button-press-v3"``, ``"adroit/door"``, ...).
        env_kwargs: passed to ``envs.make_env`` (cameras, image_size, num_points, observations, ...).
        cache_dir: cache root (default ``$RL4D_CACHE/demos`` or ``~/.cache/rl4d/demos``).
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if min_success_steps < 1:
        raise ValueError(f"min_success_steps must be >= 1, got {min_success_steps}")
    if max_attempts is not None and int(max_attempts) < num_episodes:
        raise ValueError(f"max_attempts ({max_attempts}) must be >= num_episodes ({num_episodes})")
    if not action_noise >= 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    if int(num_workers) < 1 or not worker_timeout_s > 0:
        raise ValueError(f"num_workers must be >= 1 and worker_timeout_s > 0, got {num_workers}, {worker_timeout_s}")
    env_kwargs = dict(env_kwargs or {})
    if "seed" in env_kwargs:
        raise ValueError("pass the seed as collect_demos(seed=...), not inside env_kwargs")
    config = demo_config(
        task, num_episodes, seed, env_kwargs, min_success_steps, expert_version(task), stop_after_success,
        action_noise,
    )
    key = demo_cache_key(config)
    task_dir = demo_cache_dir(cache_dir) / task.replace("/", "__")
    target = task_dir / key
    if target.exists() and not rebuild:
        return DemoDataset.load(target)
    # the same episodes cached with other observations: read them, or replay them (envs/demo_reuse.py)
    from envs.demo_reuse import cached_superset, replay_source, write_replayed

    superset = None if rebuild else cached_superset(task_dir, config)
    if superset is not None:
        if progress:
            print(f"[rl4d] demos: reusing {superset} (the same episodes, recorded with more observations)")
        return DemoDataset.load(superset)
    source = None if rebuild else replay_source(task_dir, config)

    made_task_dir = not task_dir.exists()
    task_dir.mkdir(parents=True, exist_ok=True)
    for stale in remove_dead_temp_folders(task_dir):
        print(f"[rl4d] demos: removed {stale.name}, left by a collection that was killed")
    tmp = temp_folder_for(target)
    try:
        with cache_write(tmp, "demo cache", target):
            try:
                metadata = None if source is None else write_replayed(tmp, source, config, env_kwargs, progress)
                if metadata is None:
                    metadata = _collect_into(tmp, task, config, env_kwargs, max_attempts, progress, int(num_workers),
                                             worker_timeout_s)
                metadata["key"] = key
                publish_folder(tmp, target, metadata, DemoDataset.load)
            except FileNotFoundError as err:
                if tmp.exists():
                    raise
                raise MissingCacheFileError(
                    f"the demo folder being written, {tmp}, was deleted during the collection (was the cache "
                    f"{task_dir.parent} removed?); nothing was cached, run again") from err
    finally:
        if made_task_dir and task_dir.is_dir() and not any(task_dir.iterdir()):
            task_dir.rmdir()  # a failed first collection (e.g. an env that cannot be built) leaves no folder
    return DemoDataset.load(target)


def _collect_into(
    tmp: Path, task: str, config: dict, env_kwargs: dict, max_attempts: int | None, progress: bool,
    num_workers: int = 1, worker_timeout_s: float = 1800.0,
) -> dict:
    from torchrl.collectors import Collector

    from envs.experts import make_expert

    num_episodes = config["num_episodes"]
    if num_workers > 1:  # the attempts in worker processes, handed back in attempt order (envs/parallel_demos.py)
        from envs.parallel_demos import parallel_attempts

        info, attempts = parallel_attempts(task, config["seed"], env_kwargs, config.get("action_noise", 0.0),
                                           num_workers, worker_timeout_s)
        try:
            if max_attempts is None:
                max_attempts = num_episodes * info["attempts_per_demo"]
            num_rows, kept, tried = _keep_successes(tmp, task, config, attempts, info["max_steps"], info["obs_keys"],
                                                  info["extra_keys"], max_attempts, progress)
        finally:
            attempts.close()
        return _finish(tmp, task, config, num_rows, kept, tried)
    env = _make_env(task, config["seed"], env_kwargs)
    try:
        max_steps = int(getattr(env, "max_episode_steps", None) or env.task.max_episode_steps)
        expert = make_expert(task, env, action_noise=config.get("action_noise", 0.0))
        if max_attempts is None:
            max_attempts = num_episodes * expert.controller.attempts_per_demo
        policy = _EpisodeSeedRecorder(expert)
        obs_keys = _obs_keys(env)
        extra_keys = [k for k in expert.out_keys if k != "action"]
        collector = Collector(env, policy, frames_per_batch=max_steps, total_frames=-1,
                              auto_register_policy_transforms=False)  # experts read no is_init: no InitTracker
        try:
            num_rows, kept, tried = _keep_successes(tmp, task, config, _iter_episodes(collector), max_steps, obs_keys,
                                                  extra_keys, max_attempts, progress)
        finally:
            collector.shutdown()
    finally:
        env.close()
    return _finish(tmp, task, config, num_rows, kept, tried)


def _keep_successes(tmp: Path, task: str, config: dict, attempts, max_steps: int, obs_keys: list,
                    extra_keys: list, max_attempts: int, progress: bool):
    """Write the first ``num_episodes`` successful trajectories of ``attempts`` (in attempt order) to a
    ``ReplayBuffer(LazyMemmapStorage)`` under ``tmp``; returns ``(rows written, kept episode records, attempts
    tried)``."""
    from torchrl.data import LazyMemmapStorage, ReplayBuffer
    from tqdm.auto import tqdm

    num_episodes, min_steps = config["num_episodes"], config["min_success_steps"]
    buffer = ReplayBuffer(storage=LazyMemmapStorage(num_episodes * (max_steps + 1), scratch_dir=tmp / STORAGE_DIR))
    kept: list[dict] = []
    tried = 0
    bar = tqdm(total=num_episodes, desc=f"demos {task}", disable=not progress, unit="ep")
    try:
        for traj in attempts:
            tried += 1
            success = traj.get(("next", "success")).reshape(-1)
            held_at = success_held_at(success, min_steps)
            if held_at is not None:
                if config["stop_after_success"]:
                    traj, success = traj[: held_at + 1], success[: held_at + 1]
                run = longest_success_run(success)
                rows = _labelled_clean(_episode_rows(traj, obs_keys, extra_keys, episode=len(kept)))
                episode_seed = int(traj.get("episode_seed").reshape(-1)[0])
                rows.set("episode_seed", torch.full((rows.shape[0],), episode_seed, dtype=torch.int64))
                buffer.extend(rows)
                first = int(torch.nonzero(success)[0]) + 1 if bool(success.any()) else None
                kept.append(
                    {
                        "length": traj.shape[0],
                        "seed": episode_seed,
                        "attempt": tried - 1,
                        "first_success_step": first,
                        "longest_success_run": run,
                        "final_success": bool(success[-1]),
                    }
                )
                bar.update(1)
            bar.set_postfix(tried=tried)
            if len(kept) == num_episodes or tried >= max_attempts:
                break
    finally:
        bar.close()
    num_rows = len(buffer)
    del buffer  # the storage's files are complete once the buffer is gone
    return num_rows, kept, tried


def _finish(tmp: Path, task: str, config: dict, num_rows: int, kept: list[dict], tried: int) -> dict:
    """The ``only k of n`` error when too few attempts succeeded, else the folder's metadata."""
    num_episodes, min_steps = config["num_episodes"], config["min_success_steps"]
    if len(kept) < num_episodes:
        raise RuntimeError(
            f"{task}: only {len(kept)} of {tried} expert episodes succeeded (success held >= {min_steps} steps); "
            f"needed {num_episodes}. Raise max_attempts (--data.max_attempts in the recipes), lower min_success_steps, "
            "or fix the expert."
        )
    data = TensorDict.load_memmap(tmp / STORAGE_DIR)
    columns = column_manifest(data, tmp / STORAGE_DIR, batch_dims=1)
    return {
        "format_version": FORMAT_VERSION,
        "rl4d_version": _rl4d_version(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "config": config,
        "num_rows": num_rows,
        "episode_lengths": [k["length"] for k in kept],
        "episode_seeds": [k["seed"] for k in kept],
        "episodes": kept,
        "attempts": tried,
        "kept_fraction": len(kept) / tried,
        "columns": columns,
        "checksum": _checksum(data[:num_rows]),
        "column_checksums": column_checksums(data[:num_rows]),
    }
