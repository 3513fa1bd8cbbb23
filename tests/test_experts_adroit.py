"""Adroit experts: success on fixed seeds, determinism, and no privileged state in the agents' observations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector

from envs.experts import make_expert
from envs.experts.adroit import pen_expert_factory
from envs.experts.base import ExpertPolicy, get_sim
from envs import make_env

torch.set_num_threads(1)


def _episodes(task: str, seed: int, episodes: int, policy_fn=make_expert) -> list:
    """Roll out ``episodes`` full episodes with a Collector; returns one TensorDict per episode."""
    env = make_env(task, observations=("agent_pos",), seed=seed)
    policy = policy_fn(task, env)
    steps = env.task.max_episode_steps
    collector = Collector(env, policy, frames_per_batch=steps, total_frames=steps * episodes,
                          auto_register_policy_transforms=False)
    out = [batch.clone() for batch in collector]
    collector.shutdown()
    env.close()
    return out


def test_relocate_expert_succeeds_and_is_deterministic():
    first = _episodes("adroit/relocate", seed=7, episodes=2)
    assert [bool(b["next", "success"][-1]) for b in first] == [True, True]
    again = _episodes("adroit/relocate", seed=7, episodes=1)
    torch.testing.assert_close(again[0]["action"], first[0]["action"], rtol=0, atol=0)
    assert first[0]["action"].abs().max() <= 1.0
    assert first[0]["expert", "q_des"].shape == (200, 30)


def _pen_small(task, env):
    return ExpertPolicy(pen_expert_factory(samples=8, horizon=6, knots=3)(task, env), env)


def test_pen_expert_is_deterministic_given_seed():
    """Two runs from the same env seed produce identical actions (first 20 steps, reduced planner budget)."""
    actions = []
    for _ in range(2):
        env = make_env("adroit/pen", observations=("agent_pos",), seed=3)
        policy = _pen_small("adroit/pen", env)
        td = env.reset()
        acts = []
        for _ in range(20):
            td = env.step(policy(td))
            acts.append(td["action"].clone())
            td = td["next"]
        actions.append(torch.stack(acts))
        env.close()
    torch.testing.assert_close(actions[0], actions[1], rtol=0, atol=0)
    assert actions[0].abs().max() <= 1.0 and actions[0].std() > 0


@pytest.mark.slow
def test_pen_expert_succeeds_with_reduced_budget():
    episodes = _episodes(
        "adroit/pen", seed=1000, episodes=1,
        policy_fn=lambda task, env: ExpertPolicy(pen_expert_factory(samples=16, horizon=12)(task, env), env),
    )
    assert bool(episodes[0]["next", "success"].any())


@pytest.mark.parametrize("task", ["adroit/door", "adroit/hammer", "adroit/pen", "adroit/relocate"])
def test_agent_pos_holds_robot_joints_only(task):
    """agent_pos is the robot's qpos: identical at reset across seeds (the robot always starts at rest) while the
    object/goal state differs, and its size is the actuator count (no object or goal entries appended)."""
    env = make_env(task, observations=("agent_pos",), seed=0)
    sim = get_sim(env)
    pos, obj = [], []
    for _ in range(3):
        td = env.reset()
        pos.append(td["agent_pos"].numpy().copy())
        gym_obs = sim.gym_env._get_obs()
        obj.append(np.concatenate([sim.model.body_pos.ravel(), sim.model.body_quat.ravel(),
                                   sim.model.site_pos.ravel(), gym_obs[-6:]]))
    assert pos[0].shape == (sim.model.nu,)
    np.testing.assert_array_equal(pos[0], pos[1])
    np.testing.assert_array_equal(pos[0], pos[2])
    assert not np.allclose(obj[0], obj[1]), "episodes should differ in object/goal state"
    np.testing.assert_array_equal(pos[0], sim.data.qpos[: sim.model.nu].astype(np.float32))
    env.close()


def test_hammer_expert_succeeds_and_is_deterministic():
    """Two fixed seeds (one low board, z~0.10 at seed 1004, which needs the raised aim) drive the nail home."""
    first = _episodes("adroit/hammer", seed=7, episodes=2)
    assert [bool(b["next", "success"][-1]) for b in first] == [True, True]
    again = _episodes("adroit/hammer", seed=7, episodes=1)
    torch.testing.assert_close(again[0]["action"], first[0]["action"], rtol=0, atol=0)
    assert first[0]["action"].abs().max() <= 1.0
    assert first[0]["expert", "q_des"].shape == (200, 26)


def test_door_expert_succeeds_and_is_deterministic():
    """Two fixed seeds open the door past 1.35 rad at the last step; the same seed gives the same actions."""
    first = _episodes("adroit/door", seed=7, episodes=2)
    assert [bool(b["next", "success"][-1]) for b in first] == [True, True]
    again = _episodes("adroit/door", seed=7, episodes=1)
    torch.testing.assert_close(again[0]["action"], first[0]["action"], rtol=0, atol=0)
    assert first[0]["action"].abs().max() <= 1.0
    assert first[0]["expert", "q_des"].shape == (200, 28)
