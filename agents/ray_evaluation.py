"""Evaluation episodes over Ray actors (``eval.backend="ray"``): one policy evaluated on the machines of a Ray cluster.

``Evaluator(env_factory, EvalConfig(backend="ray", n_envs=N, ...))`` hands its episodes to :class:`RayEpisodes`,
which splits them into N contiguous chunks, one per Ray actor::

    episodes 0 .. E-1  ->  actor k runs episodes [k E/N, (k+1) E/N) with a local one-env Evaluator whose
                           eval.seed is  cfg.seed + k E/N   ->  episode i runs from seed cfg.seed + i, as locally

and gathers the per-episode records in episode order, renumbered (``wave``, ``copy``, ``wave_seed``) as the local
backend with ``n_envs = N`` numbers them, so for a deterministic policy the result equals a local evaluation
(``tests/test_ray_evaluation.py``). Each actor builds its env once from the picklable env factory and keeps it
between calls (periodic evaluations during training reuse it); per call the model itself goes to the actors (a
CPU copy, put once into Ray's object store), and each actor turns it into a policy with the picklable
``policy_factory`` (e.g. ``RecedingHorizonPolicy.from_policy``). The actors run on CPU, 1 CPU and 1 torch thread
each. The video's episodes (the first ``eval.video_episodes``) come back as frames and are tiled and written here.

``ray.init()`` is called only when Ray is not initialised yet, so ``ray.init(address="auto")`` (or
``RAY_ADDRESS``) before the evaluation connects it to a running cluster. The workers must be able to import rl4d
and the env factory's modules (``pip install -e .`` on every node, or ``runtime_env={"working_dir": ...}``).

Why not TorchRL's ``RayCollector``: it streams fixed-size frame batches from its remote collectors, seeds them in a
chain (each collector's seed derived from the previous one's) and resets them on its own schedule, while rl4d's
contract is per episode: episode i starts from seed ``eval.seed + i`` and ends at its first ``done`` (or success),
and only that first episode of each env counts. Plain Ray actors that run rl4d's own ``Evaluator`` keep that
contract, and the per-episode bookkeeping (success cut, video frames) in one place.
"""
from __future__ import annotations

import copy
import dataclasses
import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torchrl.envs import EnvBase

from agents.evaluation import Evaluator
from agents.training import distributed
from agents.training.config import EvalConfig
from agents.training.user_errors import ConfigError

__all__ = ["RayEpisodes", "episode_chunks", "require_ray"]

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'rl4d[ray]'"


def require_ray():
    """The ``ray`` module, or a one-line :class:`ConfigError` saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ConfigError(f"eval.backend 'ray' needs Ray, which is not installed: {INSTALL_HINT} "
                          "(or use eval.backend 'local')") from err
    return ray


def episode_chunks(episodes: int, workers: int) -> list[range]:
    """``workers`` contiguous, nearly equal ranges covering episodes ``0 .. episodes-1`` (none empty)."""
    if not 1 <= workers <= episodes:
        raise ValueError(f"need 1 <= workers <= episodes, got {workers} workers for {episodes} episodes")
    base, extra = divmod(episodes, workers)
    starts = [k * base + min(k, extra) for k in range(workers + 1)]  # the first `extra` chunks get one more
    return [range(starts[k], starts[k + 1]) for k in range(workers)]


def _cpu_model(model: nn.Module) -> nn.Module:
    """``model`` itself when all its tensors are on the CPU, else a CPU copy (workers may have no GPU)."""
    tensors = [*model.parameters(), *model.buffers()]
    if all(t.device.type == "cpu" for t in tensors):
        return model
    return copy.deepcopy(model).cpu()


class _ClipKeepingEvaluator(Evaluator):
    """A local Evaluator that writes nothing and keeps its video episodes' frames for the caller to tile."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, out_dir="unused", **kwargs)  # an out_dir turns the video frames on ...
        self.out_dir = None  # ... but nothing is written here: the driver tiles the frames and writes the files
        self.clips: dict[int, np.ndarray] = {}

    def _save_video(self, clips, episodes, step) -> None:
        self.clips = dict(clips)


class _ChunkWorker:
    """What one Ray actor runs: a contiguous chunk of the episodes with a one-env Evaluator seeded at the chunk's
    first episode (its env built at the first call and kept)."""

    def __init__(self, env_factory: Callable[[], EnvBase], cfg: EvalConfig, policy_factory) -> None:
        torch.set_num_threads(1)  # small-op envs and policies (CONVENTIONS.md); the actor holds 1 CPU
        self.evaluator = _ClipKeepingEvaluator(env_factory, cfg, policy_factory=policy_factory)

    def run(self, model: nn.Module) -> tuple[list[dict[str, Any]], dict[int, np.ndarray], float]:
        """``(per-episode records, {seed: video frames}, rollout seconds)`` of the chunk."""
        self.evaluator.clips = {}
        with torch.no_grad():
            result = self.evaluator(model)
        return result["per_episode"], self.evaluator.clips, result["seconds_per_episode"] * result["episodes"]

    def close(self) -> None:
        self.evaluator.close()


class RayEpisodes:
    """The Ray side of an :class:`agents.evaluation.Evaluator` with ``cfg.backend == "ray"``.

    ``RayEpisodes(env_factory, cfg, policy_factory, video_seeds)(model) -> (episodes, clips, seconds_per_episode)``:
    the per-episode records in episode order, ``{seed: uint8 [T, h, w, 3]}`` for ``video_seeds`` and the mean
    rollout seconds per episode of one actor (comparable to the local backend's seconds per wave). The actors are
    started at the first call and kept until :meth:`close`.
    """

    def __init__(self, env_factory: Callable[[], EnvBase], cfg: EvalConfig, policy_factory=None,
                 video_seeds: Sequence[int] = ()) -> None:
        if distributed.world_size() > 1:
            raise ConfigError("eval.backend 'ray' evaluates from one process; under torchrun use eval.backend "
                              "'local' (the ranks split the episodes) or evaluate the checkpoints afterwards "
                              "with recipes/viewshift_eval.py --backend ray")
        self.ray = require_ray()
        self.env_factory, self.cfg, self.policy_factory = env_factory, cfg, policy_factory
        self.chunks = episode_chunks(cfg.episodes, cfg.n_envs)
        self.video_seeds = tuple(video_seeds)
        self._actors: list[Any] = []

    def _chunk_config(self, chunk: range) -> EvalConfig:
        """The local one-env config of a chunk: its episodes, seeded at its first one, with its video episodes."""
        seeds = range(self.cfg.seed + chunk.start, self.cfg.seed + chunk.stop)
        shown = [s for s in self.video_seeds if s in seeds]  # the first episodes: a prefix of the chunk's
        return dataclasses.replace(self.cfg, backend="local", n_envs=1, parallel=False, episodes=len(chunk),
                                   seed=seeds.start, save_video=bool(shown), video_episodes=max(1, len(shown)))

    def _start(self) -> None:
        ray = self.ray
        if not ray.is_initialized():
            ray.init()
        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < len(self.chunks):
            log.warning("eval.backend 'ray': %d workers of 1 CPU each but the Ray cluster has %g CPUs; the "
                        "workers beyond it wait for a free CPU", len(self.chunks), cpus)
        worker = ray.remote(num_cpus=1)(_ChunkWorker)
        self._actors = [worker.remote(self.env_factory, self._chunk_config(c), self.policy_factory)
                        for c in self.chunks]

    def __call__(self, model: nn.Module) -> tuple[list[dict[str, Any]], dict[int, np.ndarray], float]:
        if not self._actors:
            self._start()
        ray = self.ray
        model_ref = ray.put(_cpu_model(model))
        try:
            shares = ray.get([actor.run.remote(model_ref) for actor in self._actors])
        except ray.exceptions.RayError:
            self.close()  # the next call starts fresh actors
            raise
        n, seed = self.cfg.n_envs, self.cfg.seed
        episodes, clips, rollout_s = [], {}, 0.0
        for chunk, (records, chunk_clips, seconds) in zip(self.chunks, shares):
            for i, record in zip(chunk, records):  # numbered as the local backend's waves of n copies number them
                episodes.append({**record, "wave": i // n, "copy": i % n, "wave_seed": seed + i // n * n})
            clips.update(chunk_clips)
            rollout_s += seconds
        return episodes, clips, rollout_s / len(episodes)

    def close(self) -> None:
        """Close the actors' envs and end the actors (Ray itself keeps running: the caller may own it)."""
        actors, self._actors = self._actors, []
        if not actors:
            return
        try:
            self.ray.get([a.close.remote() for a in actors], timeout=60)
        except Exception as err:  # noqa: BLE001 - a dead or stuck actor is killed below either way
            log.debug("closing the Ray evaluation workers: %s", err)
        for actor in actors:
            self.ray.kill(actor)
