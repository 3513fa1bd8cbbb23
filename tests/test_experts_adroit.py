"""Adroit experts: success on fixed seeds, determinism, and no privileged state in the agents' observations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector

from envs import make_env
from envs.experts import make_expert
from envs.experts.adroit import pen_expert_factory
from envs.experts.base import ExpertPolicy, get_sim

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


def _pen_small(task, env):
    return ExpertPolicy(pen_expert_factory(rehearsals=0, samples=8, horizon=6, knots=3, iterations=1)(task, env), env)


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


def _pen_alignment(data) -> float:
    """Cosine between the pen's axis and the target's axis (what the env's success threshold 0.95 applies to)."""
    pen = data.site("object_top").xpos - data.site("object_bottom").xpos
    goal = data.site("target_top").xpos - data.site("target_bottom").xpos
    return float(pen @ goal / (np.linalg.norm(pen) * np.linalg.norm(goal)))


def test_pen_expert_reorients_pen_with_reduced_budget():
    """With a reduced budget (12 samples x 12 steps) the bare planner turns the pen from alignment -0.44 to ~0.9
    within 40 steps (seed 1000) and keeps it in the hand. Success at the last step, with rehearsal, is tested in
    tests/test_rehearsal.py on a fixed seed; the default budget's rate is measured by recipes/eval_expert.py."""
    env = make_env("adroit/pen", observations=("agent_pos",), seed=1000)
    planner = pen_expert_factory(rehearsals=0, samples=12, horizon=12, knots=3, iterations=1)("adroit/pen", env)
    policy = ExpertPolicy(planner, env)
    data = get_sim(env).data
    td = env.reset()
    start = _pen_alignment(data)
    best = start
    for _ in range(40):
        td = env.step(policy(td))["next"]
        best = max(best, _pen_alignment(data))
    assert best > start + 0.8 and best > 0.8, f"alignment only went from {start:.2f} to {best:.2f}"
    assert data.body("Object").xpos[2] > 0.2, "the pen fell out of the hand"
    env.close()


def test_pen_expert_holds_the_pen_at_the_goal_and_plans_again_when_it_drifts():
    """Once the pen has been at the goal for ``hold_after`` steps the expert repeats its last action (no planning);
    when the alignment falls below ``hold_exit`` it plans again. The goal is set to the pen's rest axis, so the
    pen starts at it."""
    from envs.experts.adroit import PenMpcExpert

    env = make_env("adroit/pen", observations=("agent_pos",), seed=5)
    env.reset()
    sim = get_sim(env)
    expert = PenMpcExpert(sim.model, samples=4, horizon=4, knots=2, hold_after=3)
    expert.reset(sim, seed=0)
    expert.goal_local = np.array([0.0, 0.0, 1.0])  # the pen body's own axis: aligned from the first step
    actions, holding = [], []
    for _ in range(8):
        actions.append(expert.act(sim))
        holding.append(float(expert.extras()["holding"][0]))
        sim.gym_env.step(actions[-1])
    assert holding == [0.0, 0.0, 0.0] + [1.0] * 5
    for held in actions[3:]:
        np.testing.assert_array_equal(held, actions[2])
    expert.goal_local = np.array([0.0, np.sin(0.4), np.cos(0.4)])  # alignment cos(0.4) = 0.92 < hold_exit
    expert.act(sim)
    assert expert.extras()["holding"][0] == 0.0
    never = PenMpcExpert(sim.model, samples=4, horizon=4, knots=2, hold_after=None)
    never.reset(sim, seed=0)
    never.goal_local = np.array([0.0, 0.0, 1.0])
    for _ in range(5):
        never.act(sim)
    assert never.extras()["holding"][0] == 0.0
    with pytest.raises(ValueError, match="hold_exit"):
        PenMpcExpert(sim.model, hold_enter=0.96, hold_exit=0.97)
    env.close()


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


# Hammer: one of the two seeds has a low board (z~0.10 at seed 1004), which needs the raised aim. Door: opened past
# 1.35 rad at the last step. q_des: the expert's desired joint configuration (the arm + hand joints of each task).
@pytest.mark.parametrize(("task", "q_des_dim"), [("adroit/relocate", 30), ("adroit/hammer", 26), ("adroit/door", 28)])
def test_expert_succeeds_and_is_deterministic(task, q_des_dim):
    """Two fixed seeds succeed at the last step; the same seed gives the same actions, inside [-1, 1]."""
    first = _episodes(task, seed=7, episodes=2)
    assert [bool(b["next", "success"][-1]) for b in first] == [True, True]
    again = _episodes(task, seed=7, episodes=1)
    torch.testing.assert_close(again[0]["action"], first[0]["action"], rtol=0, atol=0)
    assert first[0]["action"].abs().max() <= 1.0
    assert first[0]["expert", "q_des"].shape == (200, q_des_dim)
