"""envs.metaworld.build_metaworld_env skips MT1's 50 frozen goal variants: the env it builds must behave exactly as
the MT1-built env rl4d used before (same observations, rewards and success from the same seeds)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

from envs.metaworld import build_metaworld_env


def _mt1_env(env_id: str, seed: int):
    import metaworld  # noqa: F401  (registers Meta-World/MT1)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        wrapped = gym.make("Meta-World/MT1", env_name=env_id, seed=seed)
    env = wrapped.unwrapped
    env.set_task(wrapped.get_wrapper_attr("tasks")[0])
    env._freeze_rand_vec, env.seeded_rand_vec = False, True
    return env


@pytest.mark.parametrize("env_id", ["pick-place-v3"])
def test_direct_build_matches_the_mt1_build(env_id):
    a, b = _mt1_env(env_id, 3), build_metaworld_env(env_id, 3)
    assert a.observation_space == b.observation_space and a.max_path_length == b.max_path_length
    rng = np.random.default_rng(0)
    placements = []
    for episode_seed in (0, 11):
        a.seed(episode_seed)
        b.seed(episode_seed)
        obs_a, obs_b = a.reset()[0], b.reset()[0]
        np.testing.assert_array_equal(obs_a, obs_b)
        placements.append(obs_b[36:39].copy())
        for _ in range(8):
            action = rng.uniform(-1, 1, 4).astype(np.float32)
            step_a, step_b = a.step(action), b.step(action)
            np.testing.assert_array_equal(step_a[0], step_b[0])
            assert step_a[1] == step_b[1] and step_a[4]["success"] == step_b[4]["success"]
    assert not np.array_equal(*placements)  # each episode seed draws its own goal: randomisation is on
    a.close()
    b.close()
