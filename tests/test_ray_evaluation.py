"""``eval.backend "ray"``: the episodes split over Ray actors give a local evaluation's per-episode results; without
Ray installed, a one-line error says how to get it (that test runs always)."""
from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from agents.evaluation import Evaluator
from agents.ray_evaluation import episode_chunks
from agents.training import EvalConfig
from agents.training.user_errors import ConfigError
from envs import make_env

torch.set_num_threads(1)
TASK = "metaworld/reach-v3"
ROOT = Path(__file__).resolve().parents[1]


def _factory():
    return functools.partial(make_env, TASK, observations=("agent_pos", "pixels"), image_size=(32, 32))


def _policy():
    """Deterministic, and its actions depend on the observation, so every episode's goal shows in its return."""
    lin = torch.nn.Linear(4, 4)
    torch.nn.init.constant_(lin.weight, 0.3)
    torch.nn.init.constant_(lin.bias, 0.1)
    return TensorDictModule(lin, in_keys=["agent_pos"], out_keys=["action"])


def test_chunks_are_contiguous_and_cover_the_episodes():
    assert episode_chunks(4, 2) == [range(2), range(2, 4)]
    assert episode_chunks(7, 3) == [range(3), range(3, 5), range(5, 7)]
    with pytest.raises(ValueError):
        episode_chunks(2, 3)


def test_missing_ray_is_a_one_line_error_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    cfg = EvalConfig(episodes=2, n_envs=2, backend="ray", save_video=False)
    with pytest.raises(ConfigError, match=r"pip install 'rl4d\[ray\]'") as err:
        Evaluator(_factory(), cfg)
    assert "\n" not in str(err.value)


def test_ray_backend_config_checks(monkeypatch):
    with pytest.raises(ValueError, match="eval.parallel"):
        EvalConfig(episodes=2, n_envs=2, backend="ray", parallel=True)
    with pytest.raises(ValueError, match="eval.backend"):
        EvalConfig(backend="dask")
    from agents.training import distributed

    monkeypatch.setattr(distributed, "world_size", lambda: 2)  # as under torchrun
    with pytest.raises(ConfigError, match="torchrun"):
        Evaluator(_factory(), EvalConfig(episodes=2, n_envs=2, backend="ray", save_video=False))


def test_viewshift_eval_takes_the_backend_flag():
    sys.path.insert(0, str(ROOT / "recipes"))
    from viewshift_eval import ViewShiftConfig

    from agents.training import parse_config

    cfg = parse_config(ViewShiftConfig, None, ["--run_dirs", "r", "--backend", "ray", "--n_envs", "2"])
    assert cfg.backend == "ray" and cfg.n_envs == 2


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray with 2 CPUs. On the loaded 2-core test machine its start took 70 s or gave up (ray 2.61 waits
    30 s for its raylet to register): hence up to 3 tries, and the slow mark of the test that uses it."""
    ray = pytest.importorskip("ray")
    # the workers import the tests' env factory (rl4d itself is installed); MUJOCO_GL etc. come from os.environ
    path = os.pathsep.join([str(ROOT), str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])
    with pytest.MonkeyPatch.context() as patch:
        # Ray raises its workers' nice level (to 19 under a `nice -n 10` pytest): on a machine
        # busy with other jobs they then got ~1 % of a core and took > 10 min to import torch. Same level instead.
        patch.setenv("RAY_worker_niceness", "0")
        for attempt in range(3):
            try:
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                         runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}})
                break
            except Exception:  # "The current node timed out during startup" on an overloaded machine
                ray.shutdown()
                if attempt == 2:
                    raise
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_two_ray_workers_give_the_local_evaluation(local_ray, tmp_path):
    """4 episodes over 2 Ray actors (episodes 0-1 and 2-3) = the local backend with 2 env copies: the same seeds,
    successes, returns and lengths, episode by episode, and the same video of episodes 0-2 (both actors' frames)."""
    import imageio.v3 as iio

    results = {}
    for backend in ("local", "ray"):
        cfg = EvalConfig(episodes=4, n_envs=2, max_steps=8, backend=backend, video_size=32, video_episodes=3)
        with Evaluator(_factory(), cfg, out_dir=tmp_path / backend) as ev:
            results[backend] = ev(_policy(), step=3)
            if backend == "ray":
                again = ev(_policy(), step=4)  # the actors and their envs are reused
    local, ray = results["local"], results["ray"]
    assert [e["seed"] for e in ray["per_episode"]] == [100_000 + i for i in range(4)]
    assert ray["per_episode"] == local["per_episode"] == again["per_episode"]
    assert len({e["return"] for e in local["per_episode"]}) == 4  # the episodes differ: seeds matter
    for key in ("success_rate", "success_rate_any", "return_mean", "episode_length_mean", "episodes"):
        assert ray[key] == local[key]
    assert ray["seconds_per_episode"] > 0
    assert (tmp_path / "ray" / "eval_step_00000003.json").exists()
    assert iio.imread(ray["video"], index=None).shape == iio.imread(local["video"], index=None).shape
    assert (iio.imread(ray["video"], index=None) == iio.imread(local["video"], index=None)).all()
