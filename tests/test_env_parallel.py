"""make_env works inside torchrl's ParallelEnv (spawned workers: the factory is a picklable partial) and a Collector."""

import functools
import pickle

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv

from envs import make_env

torch.set_num_threads(1)


@pytest.mark.slow
def test_parallel_env_and_collector():
    factory = functools.partial(make_env, "adroit/door", image_size=(24, 32), num_points=64, seed=0)
    pickle.dumps(factory)  # spawn needs it
    env = ParallelEnv(2, factory, mp_start_method="spawn")
    try:
        td = env.rollout(3)
        assert td.shape == (2, 3)
        assert td["point_cloud"].shape == (2, 3, 64, 6) and td["pixels"].shape == (2, 3, 24, 32, 3)
        assert td["agent_pos"].shape == (2, 3, 28)
        collector = Collector(env, policy=None, frames_per_batch=8, total_frames=16)
        batches = [b for b in collector]
        collector.shutdown()
        assert len(batches) == 2 and batches[0].numel() == 8
        assert batches[0]["next", "point_cloud"].shape[-2:] == (64, 6)
        assert torch.isfinite(batches[-1]["point_cloud"]).all() and (batches[-1]["point_cloud"] != 0).any()
    finally:
        if not env.is_closed:
            env.close()
