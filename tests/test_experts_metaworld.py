"""MetaWorld scripted experts: registry, exact observation rebuild, success on real envs, determinism."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from envs import get_sim, make_env
from envs.experts import Controller, ExpertPolicy, make_expert, registered_experts
from envs.experts.metaworld import MetaWorldScriptedController, metaworld_expert_tasks, raw_observation

torch.set_num_threads(1)
warnings.filterwarnings("ignore", category=UserWarning)


def state_env(task, seed=0, steps=150):
    return make_env(task, observations=("agent_pos",), seed=seed, max_episode_steps=steps)


def test_all_50_tasks_registered_and_unknown_task_errors():
    tasks = metaworld_expert_tasks()
    assert len(tasks) == 50 and "metaworld/button-press-v3" in tasks
    assert set(tasks) <= set(registered_experts())
    env = state_env("metaworld/reach-v3")
    try:
        with pytest.raises(KeyError, match="experts exist for: .*metaworld/reach-v3"):
            make_expert("metaworld/no-such-task-v3", env)
    finally:
        env.close()


def test_rebuilt_observation_equals_the_env_observation_bit_for_bit():
    import metaworld  # noqa: F401

    raw = gym.make("Meta-World/MT1", env_name="pick-place-v3", seed=0)
    u = raw.unwrapped

    class Sim:
        gym_env = u

    ctrl = MetaWorldScriptedController("pick-place-v3")
    obs, _ = raw.reset(seed=3)
    ctrl.reset(Sim, 0)
    for _ in range(30):
        np.testing.assert_array_equal(ctrl.observation(Sim), obs)
        obs, *_ = raw.step(ctrl.act(Sim))
    prev = obs[:18].copy()
    np.testing.assert_array_equal(raw_observation(u, prev)[:18], obs[:18])
    raw.close()


@pytest.mark.parametrize(
    "task",
    [
        "metaworld/button-press-v3",
        "metaworld/reach-v3",
        "metaworld/drawer-open-v3",
        "metaworld/door-open-v3",
        "metaworld/pick-place-v3",
    ],
)
def test_expert_succeeds_on_real_env(task):
    env = state_env(task, seed=1)
    try:
        expert = make_expert(task, env)
        for _ in range(3):
            td = env.rollout(150, expert, break_when_any_done=True)
            success = td["next", "success"].reshape(-1)
            assert success.any(), f"{task}: expert never succeeded in 150 steps"
            assert td["action"].abs().max() <= 1.0
    finally:
        env.close()


def test_same_env_seed_gives_same_expert_actions_and_episodes_differ():
    def actions(seed):
        env = state_env("metaworld/pick-place-v3", seed=seed, steps=40)
        try:
            expert = make_expert("metaworld/pick-place-v3", env)
            a = env.rollout(40, expert)["action"]
            b = env.rollout(40, expert)["action"]  # the second episode: the expert must reset itself
            return a, b, get_sim(env).episode_index
        finally:
            env.close()

    a1, b1, index = actions(5)
    a2, b2, _ = actions(5)
    assert index == 1
    assert torch.equal(a1, a2) and torch.equal(b1, b2)
    assert not torch.equal(a1, b1)


class _ConstantController(Controller):
    def __init__(self, value, dim=4):
        self.value, self.dim, self.resets = value, dim, 0

    def reset(self, sim, seed):
        self.resets += 1

    def act(self, sim):
        return np.full(self.dim, self.value, dtype=np.float32)


def test_expert_policy_batch_handling_clipping_and_bad_actions():
    env = state_env("metaworld/reach-v3", steps=5)
    try:
        env.reset()
        policy = ExpertPolicy(_ConstantController(3.0), env)
        out = policy(TensorDict({}, batch_size=[]))
        assert out["action"].shape == (4,) and out["action"].max() == 1.0  # clipped into [-1, 1]
        assert policy(TensorDict({}, batch_size=[1]))["action"].shape == (1, 4)
        assert policy.controller.resets == 1  # same episode: no second reset
        with pytest.raises(ValueError, match="batch_size"):
            policy(TensorDict({}, batch_size=[2]))
        with pytest.raises(ValueError, match="shape"):
            ExpertPolicy(_ConstantController(0.0, dim=3), env)(TensorDict({}, batch_size=[]))
        with pytest.raises(ValueError, match="non-finite"):
            ExpertPolicy(_ConstantController(float("nan")), env)(TensorDict({}, batch_size=[]))
    finally:
        env.close()
