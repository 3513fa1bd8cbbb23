"""Serve a demo request from a cached set of the same episodes recorded with other observations, instead of running
the expert again (``collect_demos`` asks here before it collects).

Two demo configs (``envs.demo_collection.demo_config``) hold the same episodes when they differ only in
``env_kwargs["observations"]``: observations are rendered from the simulator state and draw no randomness, so the
expert's actions and the states they reach do not depend on which ones are recorded. Then

- a cached set with *more* observations serves the request as it is (:func:`cached_superset`; the extra columns are
  not read);
- a cached set with *fewer* observations (e.g. DP3's point clouds when DP4 asks for RGB-D too) is replayed
  (:func:`replay_source`, :func:`write_replayed`): each stored episode's executed actions re-run from its episode
  seed with the new kwargs, all in one env (``envs.demo_replay.replay_in_env``), the replayed rows checked bit for
  bit against every column the cached set holds, and written as a new cache folder under the requested key. A
  replay that departs writes nothing: one warning, and the caller runs the expert.
"""

from __future__ import annotations

import json
import shutil
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch
from tensordict import TensorDict

from envs.cache_files import STORAGE_DIR, CacheError
from envs.demo_collection import _finish, _make_env
from envs.demo_dataset import DemoDataset
from envs.demo_replay import replay_in_env

__all__ = ["cached_superset", "replay_source", "write_replayed"]

_NOT_COMPARED = ("action", "episode")
"""Replayed columns not checked against the cached ones: ``action`` is the executed action there (the cached label
is the expert's clean one under DART noise) and ``episode`` is 0 in a replay."""


def _split_observations(config: dict) -> tuple[dict, frozenset[str]]:
    """``(config without env_kwargs["observations"], those observations)``."""
    kwargs = dict(config.get("env_kwargs", {}))
    observations = frozenset(kwargs.pop("observations", ()))
    return {**config, "env_kwargs": kwargs}, observations


def _same_episode_folders(task_dir: Path, config: dict) -> Iterator[tuple[Path, frozenset[str]]]:
    """``(folder, its observations)`` of every cached folder under ``task_dir`` whose config equals ``config`` in all
    but the observations (folders with an unreadable metadata file are skipped: they are reported when they are
    asked for by their own key)."""
    rest, _ = _split_observations(config)
    for meta_path in sorted(task_dir.glob("*/metadata.json")):
        try:
            other = json.loads(meta_path.read_text())["config"]
            other_rest, observations = _split_observations(other)
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
        if other_rest == rest:
            yield meta_path.parent, observations


def cached_superset(task_dir: Path, config: dict) -> Path | None:
    """A cached folder of the same episodes whose observations include ``config``'s, or None."""
    _, wanted = _split_observations(config)
    if not wanted:
        return None
    return next((path for path, have in _same_episode_folders(task_dir, config) if wanted <= have), None)


def replay_source(task_dir: Path, config: dict) -> Path | None:
    """A cached folder of the same episodes whose observations are a proper subset of ``config``'s (the one with the
    most, so the replay is checked on the most columns), or None."""
    _, wanted = _split_observations(config)
    found = [(len(have), path) for path, have in _same_episode_folders(task_dir, config) if have and have < wanted]
    return max(found, key=lambda item: item[0])[1] if found else None


class _ReplayDeparted(Exception):
    """A replay that does not reproduce its cached episode (the message says where)."""


def _replayed_episode(env, source: DemoDataset, index: int) -> TensorDict:
    """Episode ``index`` of ``source`` (rows ``[L + 1]``) with the columns its replay in ``env`` adds;
    :class:`_ReplayDeparted` naming the first cached column the replay does not reproduce."""
    stored = source.episode(index).apply(lambda t: t.as_subclass(torch.Tensor).clone())
    try:
        replayed = replay_in_env(env, source.episode_seeds[index], source.actions(index))
    except RuntimeError as err:  # it stopped early or started from another seed
        raise _ReplayDeparted(str(err)) from err
    stored_keys = set(stored.keys(include_nested=True, leaves_only=True))
    for key in replayed.keys(include_nested=True, leaves_only=True):
        if key in stored_keys:
            if key not in _NOT_COMPARED and not torch.equal(replayed.get(key), stored.get(key)):
                raise _ReplayDeparted(f"its {key!r} differs from the cached one in episode {index}")
        else:
            stored.set(key, replayed.get(key))
    return stored


def write_replayed(tmp: Path, source_path: Path, config: dict, env_kwargs: dict, progress: bool) -> dict | None:
    """Write the episodes of the cached folder ``source_path``, replayed with ``env_kwargs``, into ``tmp`` as
    ``collect_demos`` writes a collection (``tmp/storage`` through a ``ReplayBuffer(LazyMemmapStorage)``); returns
    the folder's metadata (the source's episode records, ``replayed_from``: its key), or None after one warning when
    the source cannot be read or a replay does not reproduce it (``tmp/storage`` removed: the caller collects)."""
    from torchrl.data import LazyMemmapStorage, ReplayBuffer

    start = time.perf_counter()
    task = config["task"]
    try:
        source = DemoDataset.load(source_path)
        buffer = ReplayBuffer(storage=LazyMemmapStorage(len(source), scratch_dir=tmp / STORAGE_DIR))
        env = _make_env(task, 0, env_kwargs)  # one env for all episodes, as the collection ran them
        try:
            for index in range(source.num_episodes):
                buffer.extend(_replayed_episode(env, source, index))
        finally:
            env.close()
        num_rows = len(buffer)
        del buffer  # the storage's files are complete once the buffer is gone
    except (CacheError, _ReplayDeparted) as err:  # an env that cannot be built fails as the expert's would
        shutil.rmtree(tmp / STORAGE_DIR, ignore_errors=True)
        warnings.warn(f"{task}: could not build the demos by replaying the cached episodes of {source_path} ({err}); "
                      "running the expert instead", RuntimeWarning, stacklevel=3)
        return None
    metadata = _finish(tmp, task, config, num_rows, source.metadata["episodes"], source.metadata["attempts"])
    metadata["replayed_from"] = source_path.name
    if progress:
        print(f"[rl4d] demos: replayed {source.num_episodes} episodes from {source_path} instead of running the "
              f"expert ({time.perf_counter() - start:.0f} s)")
    return metadata
