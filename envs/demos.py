"""Expert demonstrations: collect with a TorchRL ``Collector``, store flat on disk, cache, load, replay.

Layout (docs/CONVENTIONS.md, "Demonstrations"): one row per transition, rows grouped by episode::

    row:   episode  step  <obs keys> (o_t)   action (a_t)   reward (r after a_t)   success (of o_t)  is_terminal_obs
           e        0     o_0                a_0            r_1                    False             False
           ...
           e        L-1   o_{L-1}            a_{L-1}        r_L                    ...               False
           e        L     o_L (final obs)    0              0                      success of o_L    True

The observation after the action in row ``t`` is row ``t+1``: next observations are never stored twice.
``success`` is the env's per-observation flag (``success`` of ``o_t``), so row ``t+1`` holds the success reached by
``a_t``. Controller extras (e.g. Adroit's desired joint configuration) are stored as ``("expert", name)``.

On disk (``<cache>/<task>/<key>/``): ``storage/`` is a TensorDict memory map written through a
``ReplayBuffer(LazyMemmapStorage)``; ``metadata.json`` holds the config, creation time, episode lengths, seeds,
success statistics, a column manifest (file sizes) and a SHA-256 of every column, checked on every load (caches
written before per-column checksums carry one over episode, step and action only, which is what they check). The
key is a hash of
everything that changes the data (task, env kwargs, episodes, seed, success rule, expert version); the same key
is reused, never overwritten: a new collection is written to a temporary folder and renamed into place.

Episode seeds: ``make_env(task, seed=seed)`` draws one episode seed per reset; each stored episode records its
``episode_seed`` so that :func:`replay_episode` re-runs its actions from the same initial state (these simulators
replay exactly) -- e.g. to render extra camera views later.
"""

from __future__ import annotations

import datetime
import importlib
import json
import os
import shutil
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from envs.cache_files import (
    METADATA_FILE,  # noqa: F401 - re-exported: envs.demos.METADATA_FILE
    STORAGE_DIR,
    MissingCacheFileError,
    check_checksum,
    check_column_checksums,
    column_checksums,
    column_manifest,
    config_hash,
    disk_full_error,
    open_storage,
    publish_folder,
    read_metadata,
    remove_dead_temp_folders,
    temp_folder_for,
    tensors_sha256,
)
from envs.experts.base import get_sim

__all__ = [
    "DemoDataset",
    "collect_demos",
    "demo_cache_dir",
    "demo_cache_key",
    "longest_success_run",
    "replay_episode",
    "success_held_at",
]

FORMAT_VERSION = 1
EXECUTED_ACTION = ("expert", "executed_action")  # present when demos were collected with execution noise
DEFAULT_CACHE = "~/.cache/rl4d/demos"


def demo_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path:
    """The demo cache root: ``cache_dir``, else ``$RL4D_CACHE/demos``, else ``~/.cache/rl4d/demos``."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    if os.environ.get("RL4D_CACHE"):
        return Path(os.environ["RL4D_CACHE"]).expanduser() / "demos"
    return Path(DEFAULT_CACHE).expanduser()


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


def _checksum(data: TensorDictBase) -> str:
    """The checksum of caches written before per-column checksums (kept so older rl4d versions still read)."""
    return tensors_sha256(data.get(key) for key in ("episode", "step", "action"))


def _rebuild_hint(path: Path) -> str:
    return (f"rebuild it with --data.rebuild True in the recipes (collect_demos(..., rebuild=True) in Python) or "
            f"delete {path}")


def _rl4d_version() -> str:
    try:
        from importlib.metadata import version

        return version("rl4d")
    except Exception:  # noqa: BLE001 - a source checkout without installed metadata
        return "unknown"


class DemoDataset:
    """Flat expert demonstrations on disk (memory-mapped), as loaded by :meth:`load` or :func:`collect_demos`.

    Attributes:
        path: the cache folder.
        data: the flat transition TensorDict ``[N]`` (memory-mapped, read it like any TensorDict).
        metadata: the parsed ``metadata.json``.
    """

    def __init__(self, path: Path, data: TensorDictBase, metadata: dict):
        self.path, self.data, self.metadata = Path(path), data, metadata

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True) -> DemoDataset:
        """Open a demo folder. Missing/corrupt files raise ``FileNotFoundError``/``ValueError`` naming the file."""
        path = Path(path).expanduser()
        hint = _rebuild_hint(path)
        metadata, (num_rows, columns) = read_metadata(
            path, "demo", hint, FORMAT_VERSION, lambda m: (int(m["num_rows"]), m["columns"])
        )
        data = open_storage(path, columns, "demo", hint)[:num_rows]
        if verify and "column_checksums" in metadata:
            check_column_checksums(path, data, metadata, "demo", hint)
        elif verify:
            check_checksum(path, _checksum(data), metadata, "demo", hint)
        return cls(path, data, metadata)

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return self.data.shape[0]

    @property
    def task(self) -> str:
        return self.metadata["config"]["task"]

    @property
    def num_episodes(self) -> int:
        return len(self.metadata["episode_lengths"])

    @property
    def episode_lengths(self) -> list[int]:
        """Actions per episode (each episode has one more row: its final observation)."""
        return list(self.metadata["episode_lengths"])

    @property
    def episode_seeds(self) -> list[int]:
        return list(self.metadata["episode_seeds"])

    def episode(self, index: int) -> TensorDictBase:
        """Rows of episode ``index`` (``L + 1`` rows, the last is the final observation)."""
        if not 0 <= index < self.num_episodes:
            raise IndexError(f"episode {index} out of range for {self.num_episodes} episodes")
        first = int(np.sum([n + 1 for n in self.episode_lengths[:index]], dtype=np.int64))
        return self.data[first : first + self.episode_lengths[index] + 1]

    def actions(self, index: int) -> torch.Tensor:
        """The executed actions of episode ``index``: ``[L, A]`` (with execution noise these differ from the
        ``action`` labels)."""
        rows = self.episode(index)
        key = EXECUTED_ACTION if EXECUTED_ACTION in rows.keys(include_nested=True) else "action"
        return rows.get(key)[:-1].as_subclass(torch.Tensor).clone()

    def to_memory(self, device: torch.device | str = "cpu") -> TensorDict:
        """The whole table copied into (device) memory."""
        return self.data.apply(lambda t: t.as_subclass(torch.Tensor).to(device, copy=True))

    def replay_buffer(self, batch_size: int | None = None, sampler: Any = None):
        """A TorchRL ``ReplayBuffer`` over this table (``TensorStorage`` on the memory map, no copy)."""
        from torchrl.data import ReplayBuffer, TensorStorage

        kwargs = {"sampler": sampler} if sampler is not None else {}
        return ReplayBuffer(
            storage=TensorStorage(self.data, max_size=len(self)), batch_size=batch_size, **kwargs
        )

    def replay(self, index: int, env_kwargs: dict | None = None) -> TensorDict:
        """Re-run episode ``index`` (its actions from its seed) in an env built with ``env_kwargs``
        (default: the kwargs it was collected with), e.g. to render other cameras. Same layout as ``episode``."""
        cfg = self.metadata["config"]
        kwargs = cfg["env_kwargs"] if env_kwargs is None else env_kwargs
        return replay_episode(self.task, self.episode_seeds[index], self.actions(index), env_kwargs=kwargs)

    def __repr__(self) -> str:
        return f"DemoDataset({self.task!r}, episodes={self.num_episodes}, rows={len(self)}, path={str(self.path)!r})"


class _EpisodeSeedRecorder(TensorDictModuleBase):
    """Runs the expert and writes the simulator's current ``episode_seed`` (int64 ``[1]``) beside the action."""

    def __init__(self, expert):
        super().__init__()
        self.expert = expert
        self.in_keys = []
        self.out_keys = list(expert.out_keys) + ["episode_seed"]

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
    """Complete trajectories from a collector stream, in order (pieces split across batches are joined)."""
    pending: list[TensorDictBase] = []
    for batch in collector:
        traj_ids = batch.get(("collector", "traj_ids")).reshape(-1)
        done = batch.get(("next", "done")).reshape(-1)
        start = 0
        for end in range(1, len(traj_ids) + 1):
            if end == len(traj_ids) or traj_ids[end] != traj_ids[end - 1]:
                piece = batch[start:end]
                pending.append(piece)
                if bool(done[end - 1]):
                    yield torch.cat(pending, 0) if len(pending) > 1 else pending[0]
                    pending = []
                start = end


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
) -> DemoDataset:
    """Expert demonstrations for ``task``: ``num_episodes`` successful episodes, cached on disk.

    An episode is kept when its success flag stays on for at least ``min_success_steps`` consecutive steps
    (DP3 keeps episodes whose success held for several steps; a single-step success is often a fluke).
    At most ``max_attempts`` episodes (default: the expert's ``attempts_per_demo`` x ``num_episodes``, 3x for
    reliable experts) are tried; fewer successes raise
    ``RuntimeError`` saying how many succeeded. A cache folder with the same key is reused (after checking it);
    ``rebuild=True`` replaces it. Same arguments -> identical demos.

    With ``stop_after_success=True`` each stored episode ends at the step where its success has been held for
    ``min_success_steps`` steps (the rest of the env episode is dropped): several MetaWorld scripted policies
    succeed and then undo it before the episode's end (see docs/data.md), which is poor imitation data.

    With ``action_noise > 0`` the env executes the expert's action plus Gaussian noise of that std (DART, see
    ``envs.experts.ExpertPolicy``): ``action`` holds the expert's clean action (the label a policy learns) and
    ``("expert", "executed_action")`` what the env executed (what :meth:`DemoDataset.replay` plays).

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
    superset = None if rebuild else _cached_superset(task_dir, config)
    if superset is not None:
        if progress:
            print(f"[rl4d] demos: reusing {superset} (the same episodes, recorded with more observations)")
        return DemoDataset.load(superset)

    made_task_dir = not task_dir.exists()
    task_dir.mkdir(parents=True, exist_ok=True)
    for stale in remove_dead_temp_folders(task_dir):
        print(f"[rl4d] demos: removed {stale.name}, left by a collection that was killed")
    tmp = temp_folder_for(target)
    try:
        metadata = _collect_into(tmp, task, config, env_kwargs, max_attempts, progress)
        metadata["key"] = key
        publish_folder(tmp, target, metadata, DemoDataset.load)
    except FileNotFoundError as err:
        if tmp.exists():
            raise
        raise MissingCacheFileError(f"the demo folder being written, {tmp}, was deleted during the collection (was "
                                    f"the cache {task_dir.parent} removed?); nothing was cached, run again") from err
    except OSError as err:
        full = disk_full_error(err, "demo cache", target)
        if full is None:
            raise
        raise full from err
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if made_task_dir and task_dir.is_dir() and not any(task_dir.iterdir()):
            task_dir.rmdir()  # a failed first collection (e.g. an env that cannot be built) leaves no folder
    return DemoDataset.load(target)


def _cached_superset(task_dir: Path, config: dict) -> Path | None:
    """A cached demo folder of the same episodes whose observations include ``config``'s, or None.

    Observations are rendered from the simulator state and consume no randomness, so a column of such a set
    equals the column a fresh collection would record (tests/test_demos.py checks it); reusing it spares the
    expert's run (minutes per episode for the pen MPC). Its extra columns are simply not read."""
    wanted = set(config["env_kwargs"].get("observations", ()))
    rest = {**config, "env_kwargs": {k: v for k, v in config["env_kwargs"].items() if k != "observations"}}
    for meta_path in sorted(task_dir.glob("*/metadata.json")):
        try:
            other = json.loads(meta_path.read_text())["config"]
        except (OSError, ValueError, KeyError, TypeError):
            continue  # a broken folder is reported when it is asked for by its own key, not here
        kwargs = dict(other.get("env_kwargs", {}))
        observations = set(kwargs.pop("observations", ()))
        if wanted and wanted <= observations and {**other, "env_kwargs": kwargs} == rest:
            return meta_path.parent
    return None


def _collect_into(
    tmp: Path, task: str, config: dict, env_kwargs: dict, max_attempts: int | None, progress: bool
) -> dict:
    from torchrl.collectors import Collector
    from torchrl.data import LazyMemmapStorage, ReplayBuffer
    from tqdm.auto import tqdm

    from envs.experts import make_expert

    num_episodes, min_steps = config["num_episodes"], config["min_success_steps"]
    env = _make_env(task, config["seed"], env_kwargs)
    try:
        max_steps = int(getattr(env, "max_episode_steps", None) or env.task.max_episode_steps)
        expert = make_expert(task, env, action_noise=config.get("action_noise", 0.0))
        if max_attempts is None:
            max_attempts = num_episodes * expert.controller.attempts_per_demo
        policy = _EpisodeSeedRecorder(expert)
        obs_keys = _obs_keys(env)
        extra_keys = [k for k in expert.out_keys if k != "action"]
        collector = Collector(env, policy, frames_per_batch=max_steps, total_frames=-1)
        buffer = ReplayBuffer(
            storage=LazyMemmapStorage(num_episodes * (max_steps + 1), scratch_dir=tmp / STORAGE_DIR)
        )
        kept: list[dict] = []
        tried = 0
        bar = tqdm(total=num_episodes, desc=f"demos {task}", disable=not progress, unit="ep")
        try:
            for traj in _iter_episodes(collector):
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
            collector.shutdown()
    finally:
        env.close()
    if len(kept) < num_episodes:
        raise RuntimeError(
            f"{task}: only {len(kept)} of {tried} expert episodes succeeded (success held >= {min_steps} steps); "
            f"needed {num_episodes}. Raise max_attempts (--data.max_attempts in the recipes), lower min_success_steps, "
            "or fix the expert."
        )
    num_rows = len(buffer)
    del buffer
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


class _ActionReplayer(TensorDictModuleBase):
    """Plays a fixed action sequence ``[L, A]``, one per call."""

    def __init__(self, actions: torch.Tensor):
        super().__init__()
        self.actions, self.t = actions, 0
        self.in_keys, self.out_keys = [], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.t >= self.actions.shape[0]:
            raise RuntimeError(f"replay asked for action {self.t} of {self.actions.shape[0]}")
        tensordict.set("action", self.actions[self.t].to(tensordict.device))
        self.t += 1
        return tensordict


def replay_episode(
    task: str,
    episode_seed: int,
    actions: torch.Tensor | np.ndarray | Sequence,
    env_kwargs: dict | None = None,
) -> TensorDict:
    """Re-run ``actions`` ``[L, A]`` from the initial state of ``episode_seed``; returns rows ``[L + 1]`` in the
    demo layout (observations re-rendered with ``env_kwargs``, e.g. other cameras)."""
    env_kwargs = dict(env_kwargs or {})
    actions = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    if actions.ndim != 2 or actions.shape[0] < 1:
        raise ValueError(f"actions must be [L, A] with L >= 1, got shape {tuple(actions.shape)}")
    env = _make_env(task, 0, env_kwargs)
    try:
        env.set_next_episode_seed(int(episode_seed))
        obs_keys = _obs_keys(env)
        traj = env.rollout(
            actions.shape[0], _ActionReplayer(actions), auto_reset=True, break_when_any_done=False
        )
        if traj.shape[0] != actions.shape[0]:
            raise RuntimeError(f"replay stopped after {traj.shape[0]} of {actions.shape[0]} actions")
        started = int(get_sim(env).episode_seed)
        if started != int(episode_seed):
            raise RuntimeError(f"replay started from episode seed {started}, wanted {episode_seed}")
        rows = _episode_rows(traj, obs_keys, [], episode=0)
    finally:
        env.close()
    return rows
