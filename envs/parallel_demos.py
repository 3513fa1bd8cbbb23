"""Demo collection in ``W`` worker processes that gives the demos a single process gives, byte for byte.

``collect_demos(..., num_workers=W)`` with ``W > 1`` runs the attempts (expert episodes) through a TorchRL
``ParallelEnv`` of ``W`` copies of the task's env, each with the expert inside its worker
(:class:`ExpertAttempts`, a ``Transform`` that writes the expert's next action into the observation, so the
collector's policy in the parent only copies it to ``action``)::

    attempt i  ->  episode seed  attempt_episode_seeds(seed, ...)[i]   (what the single env's i-th reset draws)
    worker j   ->  at each reset takes the next free attempt index (a counter shared by the workers), so a slow
                   episode on one worker never idles the other
    parent     ->  Collector batches [W, T] -> trajectories joined by trajectory id -> yielded in attempt order

A rollout is a deterministic function of its episode seed (``envs.experts.ExpertPolicy`` seeds the controller and
the DART noise from it), so attempt i is the episode the single-process collection plays as its attempt i, and
keeping the first ``num_episodes`` successes in attempt order keeps the same demos (the single process's
``Collector`` must not call the expert outside the rollout either: ``envs.experts.ExpertPolicy.spec``). The workers
are watched by ``common.env_workers.WatchedParallelEnv``, as the evaluation's are: a worker that cannot build its
env or dies raises ``EnvWorkerDied`` naming it (index, pid, signal), one that does not answer within
``step_timeout_s`` is killed and raises ``EnvWorkerHung``; both are ``RunFailure``s (one line from a recipe).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform

from common.env_workers import (
    EnvWorkerDied,
    EnvWorkerHung,
    WatchedParallelEnv,
    dead_worker_error,
    worker_processes,
)

__all__ = ["DEMO_KEY", "ExpertAttempts", "attempt_episode_seeds", "parallel_attempts"]

DEMO_KEY = "demo"
"""Root of the entries :class:`ExpertAttempts` adds to the observation: ``("demo", "attempt")`` int64 ``[1]``,
``("demo", "expert_action")`` float32 ``[A]`` (the action to execute next; zeros after the episode's last step)."""
ATTEMPT = (DEMO_KEY, "attempt")
EXPERT_ACTION = (DEMO_KEY, "expert_action")
WHAT = "demo collection"
"""How the worker errors name what stopped."""
SEED_BOUND = 2**31 - 1
"""``TaskEnv`` draws each episode seed as ``rng.integers(0, SEED_BOUND)`` from ``np.random.default_rng(seed)``."""


def attempt_episode_seeds(seed: int, count: int) -> list[int]:
    """Episode seeds of attempts ``0 .. count - 1``: the seeds ``make_env(task, seed=seed)`` draws at its first
    ``count`` resets (``envs.task_env.TaskEnv._reset``), which the single-process collection's attempts run from."""
    rng = np.random.default_rng(seed)
    return [int(rng.integers(0, SEED_BOUND)) for _ in range(count)]


class ExpertAttempts(Transform):
    """Runs the task's expert inside the env (worker) and starts every episode from its attempt's seed.

    At each reset it takes the next attempt index ``k`` from ``counter`` (a ``multiprocessing.Value`` shared by
    the workers) and resets the env with episode seed ``attempt_episode_seeds(seed, k + 1)[k]``; after the reset
    and after every step that does not end the episode it runs the expert on the simulator and writes its outputs
    to the observation: ``("demo", "expert_action")``, the controller's ``("expert", name)`` extras (and
    ``("expert", "clean_action")`` with execution noise), ``episode_seed`` ``[1]`` and ``("demo", "attempt")``.
    The expert is called at the same states as in the single-process collection (never on an episode's final
    state), so its controller and noise streams match it call for call.
    """

    def __init__(self, expert, seed: int, counter) -> None:
        super().__init__(in_keys=[], out_keys=[])
        object.__setattr__(self, "expert", expert)  # not a child module: it holds the env
        self.seed_rng = np.random.default_rng(seed)
        self.seeds: list[int] = []
        self.counter = counter
        self.attempt = -1
        self._zeros: TensorDict | None = None

    def _seed_of(self, attempt: int) -> int:
        while len(self.seeds) <= attempt:
            self.seeds.append(int(self.seed_rng.integers(0, SEED_BOUND)))
        return self.seeds[attempt]

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        with self.counter.get_lock():
            self.attempt = int(self.counter.value)
            self.counter.value += 1
        self.parent.set_next_episode_seed(self._seed_of(self.attempt))
        return tensordict

    def _expert_outputs(self, done: bool) -> TensorDict:
        if done:  # the episode is over: its final state gets no action (the single-process collection asks none)
            out = self._zeros.clone()
        else:
            out = self.expert(TensorDict({}, batch_size=()))
            out.rename_key_("action", EXPERT_ACTION)
            self._zeros = out.apply(torch.zeros_like)
        out.set("episode_seed", torch.tensor([int(self.expert.sim.episode_seed)], dtype=torch.int64))
        out.set(ATTEMPT, torch.tensor([self.attempt], dtype=torch.int64))
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.update(self._expert_outputs(done=False))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.update(self._expert_outputs(done=bool(next_tensordict.get("done").any())))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec.clone()
        outputs = self.expert.spec.clone()  # action, ("expert", name) extras, clean_action with noise
        outputs = outputs if spec.device is None else outputs.to(spec.device)
        spec[EXPERT_ACTION] = outputs["action"]
        for key in outputs.keys(True, True):
            if key != "action":
                spec[key] = outputs[key]
        spec["episode_seed"] = Unbounded(shape=(1,), dtype=torch.int64, device=spec.device)
        spec[ATTEMPT] = Unbounded(shape=(1,), dtype=torch.int64, device=spec.device)
        return spec


class _DemoWorkerEnv(TransformedEnv):
    """A worker's env: the task's env with :class:`ExpertAttempts` on top; :meth:`collection_info` tells the
    parent what the single-process collection reads from its own env and expert."""

    def collection_info(self) -> dict:
        attempts = self.transform if isinstance(self.transform, ExpertAttempts) else self.transform[-1]
        expert = attempts.expert
        return {
            "max_steps": int(self.base_env.max_episode_steps),
            "attempts_per_demo": int(expert.controller.attempts_per_demo),
            "extra_keys": [k for k in expert.out_keys if k != "action"],
        }


def _worker_env(task: str, seed: int, env_kwargs: dict, action_noise: float, counter) -> _DemoWorkerEnv:
    """Module-level (picklable) so each ``ParallelEnv`` worker builds its own env and expert."""
    import envs
    from envs.experts import make_expert

    env = envs.make_env(task, seed=seed, **env_kwargs)
    expert = make_expert(task, env, action_noise=action_noise)
    return _DemoWorkerEnv(env, ExpertAttempts(expert, seed, counter), auto_unwrap=False)


class _CopyExpertAction(TensorDictModuleBase):
    """The collector's policy: the action is the one the expert wrote into the observation in the worker."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [EXPERT_ACTION], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set("action", tensordict.get(EXPERT_ACTION).clone())


def parallel_attempts(task: str, seed: int, env_kwargs: dict, action_noise: float, num_workers: int,
                      step_timeout_s: float) -> tuple[dict, Iterator[TensorDictBase]]:
    """Start ``num_workers`` workers; returns what the single-process collection reads from its env and expert
    (``max_steps``, ``attempts_per_demo``, ``extra_keys``, ``obs_keys``) and an iterator of complete attempt
    trajectories ``[L]`` in attempt order (with ``episode_seed`` ``[L, 1]``). Closing the iterator (or a failure)
    shuts the workers down."""
    import multiprocessing

    counter = multiprocessing.get_context("spawn").Value("q", 0)
    try:
        env = WatchedParallelEnv(num_workers, _worker_env, mp_start_method="spawn", step_timeout_s=step_timeout_s,
                                 create_env_kwargs=[{"task": task, "seed": seed, "env_kwargs": env_kwargs,
                                                     "action_noise": action_noise, "counter": counter}] * num_workers,
                                 metadata_from_workers=True)  # a list: TorchRL would deep-copy one dict and counter
    except EnvWorkerDied as err:  # a worker could not build its env or expert
        raise EnvWorkerDied(f"{WHAT} stopped: {err}") from err
    workers = worker_processes(env)  # noted now: TorchRL forgets its worker list when one dies
    try:
        info = _checked(workers, lambda: env.collection_info()[0])
        info["obs_keys"] = [k for k in env.observation_spec.keys(True, True)
                            if (k if isinstance(k, str) else k[0]) not in (DEMO_KEY, "expert", "episode_seed")]
    except BaseException:
        _close_after_failure(env)
        raise
    return info, _attempts_in_order(env, workers, info["max_steps"], num_workers)


def _close_after_failure(env: WatchedParallelEnv) -> None:
    """Close workers a failure may have left half shut down, without hiding that failure behind TorchRL's own
    complaint about them."""
    try:
        env.close(raise_if_closed=False)
    except Exception as err:  # noqa: BLE001 - the env is broken either way; the caller raises the cause
        logging.getLogger(__name__).debug("closing the failed demo workers: %s", err)


def _checked(workers: list, run):
    """``run()``, with a hung or dead worker (``workers`` from ``worker_processes``) as one line saying that
    nothing was cached."""
    try:
        return run()
    except EnvWorkerHung as err:
        raise EnvWorkerHung(f"{WHAT} stopped: {err} (raise collect_demos' worker_timeout_s if the expert is only "
                            "slow); nothing was cached") from err
    except Exception as err:
        died = dead_worker_error(workers, WHAT)
        if died is not None:
            raise EnvWorkerDied(f"{died}; nothing was cached, run again") from err
        raise


def _attempts_in_order(env: WatchedParallelEnv, workers: list, max_steps: int,
                       num_workers: int) -> Iterator[TensorDictBase]:
    from torchrl.collectors import Collector
    from torchrl.collectors.utils import split_trajectories

    collector, failed = None, True
    try:
        collector = _checked(workers, lambda: Collector(env, _CopyExpertAction(), total_frames=-1,  # resets env
                                                        frames_per_batch=num_workers * max_steps))
        batches = iter(collector)
        pending: dict[int, list[TensorDictBase]] = {}  # trajectory id -> its pieces so far
        finished: dict[int, TensorDictBase] = {}  # attempt -> its trajectory, until its turn comes
        next_attempt = 0
        while True:
            batch = _checked(workers, lambda: next(batches))
            for padded in split_trajectories(batch, trajectory_key=("collector", "traj_ids")):
                piece = padded[padded.get(("collector", "mask"))].exclude(("collector", "mask"))
                traj_id = int(piece.get(("collector", "traj_ids"))[0])
                pending.setdefault(traj_id, []).append(piece)
                if bool(piece.get(("next", "done"))[-1].all()):
                    pieces = pending.pop(traj_id)
                    traj = torch.cat(pieces, 0) if len(pieces) > 1 else pieces[0]
                    finished[int(traj.get(ATTEMPT)[0])] = traj
            while next_attempt in finished:
                failed = False  # closing the iterator here (the caller has enough) is no failure
                yield finished.pop(next_attempt)
                failed = True
                next_attempt += 1
    finally:
        if failed:
            _close_after_failure(env)
        else:
            if collector is not None:
                collector.shutdown(close_env=False)
            env.close(raise_if_closed=False)
