"""Demo collection in worker processes (``collect_demos(num_workers=2)``): the same bytes, seeds and metadata as one
process (also a stateful expert's first demo: hammer), the same errors, the same cache key; a worker that fails is
named in one ``RunFailure`` line and nothing is cached. Every test that starts workers is marked slow: each worker
imports torch and builds its env (~10 s here unloaded, 1-2 min under the load of two trainings); the fast test of
the cause (no expert call outside the rollout) needs none."""

import json
import multiprocessing
import os
import signal
import warnings

import numpy as np
import pytest
import torch

from agents.training.user_errors import run_cli
from common.env_workers import EnvWorkerDied, EnvWorkerHung
from envs import demo_collection
from envs.demos import collect_demos
from envs.experts import Controller
from envs.parallel_demos import attempt_episode_seeds, parallel_attempts

torch.set_num_threads(1)
warnings.filterwarnings("ignore", category=UserWarning)

TASK = "metaworld/reach-v3"  # with 60 steps attempt 2 (seed 0) fails: the kept set skips an attempt
KWARGS = {"observations": ("agent_pos", "point_cloud"), "image_size": (16, 16), "num_points": 32,
          "max_episode_steps": 60}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("parallel_demo_cache")


@pytest.fixture(scope="module")
def one_worker(cache):
    return collect_demos(TASK, 3, seed=0, env_kwargs=KWARGS, cache_dir=cache / "w1", progress=False)


@pytest.mark.slow
def test_two_workers_cache_the_same_demos_as_one(one_worker, cache):
    two = collect_demos(TASK, 3, seed=0, env_kwargs=KWARGS, cache_dir=cache / "w2", progress=False, num_workers=2)
    assert two.path.name == one_worker.path.name  # the worker count is not part of the cache key
    meta_1, meta_2 = (json.loads((ds.path / "metadata.json").read_text()) for ds in (one_worker, two))
    meta_1.pop("created"), meta_2.pop("created")
    assert meta_2 == meta_1  # checksums, episode seeds, attempts, lengths, column manifest
    assert [e["attempt"] for e in meta_1["episodes"]] != [0, 1, 2]  # a failed attempt was skipped in both
    assert meta_1["episode_seeds"] == [attempt_episode_seeds(0, 4)[e["attempt"]] for e in meta_1["episodes"]]
    for key in ("action", "point_cloud", "episode_seed"):
        assert torch.equal(two.data[key], one_worker.data[key])


@pytest.mark.slow
def test_the_worker_count_does_not_change_the_cache_key(one_worker, cache, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("recollected although the demos are cached")

    monkeypatch.setattr(demo_collection, "_collect_into", boom)
    again = collect_demos(TASK, 3, seed=0, env_kwargs=KWARGS, cache_dir=cache / "w1", progress=False, num_workers=2)
    assert again.path == one_worker.path


@pytest.mark.slow
def test_too_few_successes_raise_the_same_error_with_two_workers(tmp_path):
    with pytest.raises(RuntimeError, match="only 0 of 2 expert episodes succeeded"):
        collect_demos(TASK, 1, seed=0, env_kwargs={**KWARGS, "max_episode_steps": 20}, cache_dir=tmp_path,
                      max_attempts=2, progress=False, num_workers=2)
    task_dir = tmp_path / TASK.replace("/", "__")
    assert not task_dir.exists() or not list(task_dir.iterdir())  # nothing half-written


@pytest.mark.slow
def test_a_failing_worker_is_named_and_nothing_is_cached(tmp_path):
    with pytest.raises(EnvWorkerDied, match=r"demo collection stopped: an env worker could not build .*worker \d"):
        collect_demos(TASK, 1, seed=0, env_kwargs={**KWARGS, "observations": ("no_such_key",)},
                      cache_dir=tmp_path, progress=False, num_workers=2)
    task_dir = tmp_path / TASK.replace("/", "__")
    assert not task_dir.exists() or not list(task_dir.iterdir())


@pytest.mark.slow
def test_a_worker_that_does_not_answer_in_time_is_killed_and_named(tmp_path):
    with pytest.raises(EnvWorkerHung, match=r"worker \d \(pid \d+\).* did not answer within 0.0001 s"):
        collect_demos(TASK, 1, seed=0, env_kwargs=KWARGS, cache_dir=tmp_path, progress=False, num_workers=2,
                      worker_timeout_s=1e-4)  # a reset (render, cloud, expert) takes longer than 0.1 ms
    task_dir = tmp_path / TASK.replace("/", "__")
    assert not task_dir.exists() or not list(task_dir.iterdir())


def test_bad_worker_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_workers"):
        collect_demos(TASK, 1, cache_dir=tmp_path, num_workers=0)
    with pytest.raises(ValueError, match="worker_timeout_s"):
        collect_demos(TASK, 1, cache_dir=tmp_path, num_workers=2, worker_timeout_s=0)


HAMMER_KWARGS = {"observations": ("agent_pos",), "max_episode_steps": 120}
"""No rendering; 120 steps: its expert ends the reach at step 20 and first succeeds at step 111 (seed 0)."""


@pytest.mark.slow
def test_two_workers_give_the_first_hammer_demo_of_one(tmp_path):
    # The expert is stateful (a phase clock): a Collector that probed the policy once on the first reset (it does,
    # unless the policy has a spec) put one process's first episode a step ahead of the workers' from step 20 on.
    one, two = (collect_demos("adroit/hammer", 1, seed=0, env_kwargs=HAMMER_KWARGS, cache_dir=tmp_path / f"w{w}",
                              progress=False, num_workers=w) for w in (1, 2))
    for key in ("action", "agent_pos", ("expert", "q_des")):
        assert torch.equal(two.data[key], one.data[key]), key
    meta_1, meta_2 = (json.loads((ds.path / "metadata.json").read_text()) for ds in (one, two))
    assert meta_2["checksum"] == meta_1["checksum"]


class _CountingController(Controller):
    """Counts ``act`` calls; acts with zeros."""

    def __init__(self, action_dim: int) -> None:
        self.action_dim, self.calls = action_dim, 0

    def reset(self, sim, seed: int) -> None:
        pass

    def act(self, sim) -> np.ndarray:
        self.calls += 1
        return np.zeros(self.action_dim, dtype=np.float32)


def test_the_single_process_collector_calls_the_expert_only_in_the_rollout():
    # The invariant behind W = 1 == W = 2: every expert call is a step of the episode (none to probe the policy).
    from torchrl.collectors import Collector

    from envs import make_env
    from envs.experts import ExpertPolicy

    env = make_env(TASK, seed=0, observations=("agent_pos",), max_episode_steps=4)
    controller = _CountingController(int(env.action_spec.shape[-1]))
    recorder = demo_collection._EpisodeSeedRecorder(ExpertPolicy(controller, env, action_noise=0.1))
    collector = Collector(env, recorder, frames_per_batch=4, total_frames=4)
    try:
        assert controller.calls == 0
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert controller.calls == 4  # one per step
    assert batch.get(("expert", "clean_action")).shape == (4, controller.action_dim)
    assert batch.get("episode_seed").shape == (4, 1)


@pytest.mark.slow
def test_a_killed_worker_is_one_line_from_a_recipe(capsys):
    before = {p.pid for p in multiprocessing.active_children()}
    _, attempts = parallel_attempts(TASK, 0, KWARGS, 0.0, 2, step_timeout_s=120.0)
    try:
        victim = next(p for p in multiprocessing.active_children() if p.pid not in before)
        os.kill(victim.pid, signal.SIGKILL)
        with pytest.raises(SystemExit) as stopped:
            run_cli(lambda argv: list(attempts), [])
    finally:
        attempts.close()
    assert stopped.value.code == 1  # a RunFailure (EnvWorkerDied): one line on stderr, no traceback
    assert isinstance(stopped.value.__context__, EnvWorkerDied)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, lines
    assert lines[0].startswith("error: demo collection stopped: env worker ")
    assert f"(pid {victim.pid}) was killed by SIGKILL; nothing was cached, run again" in lines[0]
