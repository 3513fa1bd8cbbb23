"""Demo collection in worker processes (``collect_demos(num_workers=2)``): the same bytes, seeds and metadata as one
process, the same errors, the same cache key; a worker that fails is named and nothing is cached. Every test that
starts workers is marked slow: each worker imports torch and builds its env (~10 s here unloaded, minutes under
the load of two trainings)."""

import json
import warnings

import pytest
import torch

from envs import demo_collection
from envs.demos import collect_demos
from envs.parallel_demos import DemoWorkerError, attempt_episode_seeds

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
    with pytest.raises(DemoWorkerError, match=r"a worker could not build its env or expert .*worker \d"):
        collect_demos(TASK, 1, seed=0, env_kwargs={**KWARGS, "observations": ("no_such_key",)},
                      cache_dir=tmp_path, progress=False, num_workers=2)
    task_dir = tmp_path / TASK.replace("/", "__")
    assert not task_dir.exists() or not list(task_dir.iterdir())


@pytest.mark.slow
def test_a_worker_that_does_not_answer_in_time_is_killed_and_named(tmp_path):
    with pytest.raises(DemoWorkerError, match=r"worker \d \(pid \d+\).* did not answer within 0.0001 s"):
        collect_demos(TASK, 1, seed=0, env_kwargs=KWARGS, cache_dir=tmp_path, progress=False, num_workers=2,
                      worker_timeout_s=1e-4)  # a reset (render, cloud, expert) takes longer than 0.1 ms
    task_dir = tmp_path / TASK.replace("/", "__")
    assert not task_dir.exists() or not list(task_dir.iterdir())


def test_bad_worker_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_workers"):
        collect_demos(TASK, 1, cache_dir=tmp_path, num_workers=0)
    with pytest.raises(ValueError, match="worker_timeout_s"):
        collect_demos(TASK, 1, cache_dir=tmp_path, num_workers=2, worker_timeout_s=0)
