"""Rehearsal: private episodes on the simulator, exact playback of the kept one, live fallback (tiny pen planner)."""

import numpy as np
import pytest
import torch

from envs import get_sim, make_env
from envs.experts import ExpertPolicy
from envs.experts.adroit import PenMpcExpert, Rehearsal, pen_expert_factory

STEPS = 25


def _env(seed=5):
    return make_env("adroit/pen", observations=("agent_pos",), seed=seed, max_episode_steps=STEPS)


def _rehearsal(env, attempts=2, keep=lambda flags: True):
    planner = PenMpcExpert(get_sim(env).model, samples=6, horizon=6, knots=2, iterations=1)
    return Rehearsal(planner, episode_steps=STEPS, attempts=attempts, keep=keep)


def _run(env, policy):
    """One episode through the policy: (actions [T, A], rehearsal extra [T], qpos before each step [T, nq])."""
    td = env.reset()
    sim = get_sim(env)
    actions, which, qpos = [], [], []
    for _ in range(STEPS):
        qpos.append(sim.data.qpos.copy())
        td = policy(td)
        actions.append(td["action"].numpy().copy())
        which.append(float(td["expert", "rehearsal"]))
        td = env.step(td)["next"]
    return np.stack(actions), np.array(which), np.stack(qpos)


def test_playback_reproduces_the_kept_rehearsal_exactly():
    env = _env()
    controller = _rehearsal(env)
    policy = ExpertPolicy(controller, env)
    td = env.reset()
    policy.reset_if_new_episode()  # rehearses now, from the state the env was reset to
    rehearsed = [(q, a) for q, _, a in controller.playback]
    assert controller.attempt == 1 and len(rehearsed) == STEPS
    sim = get_sim(env)
    for q, a in rehearsed:
        np.testing.assert_array_equal(sim.data.qpos, q)  # the real episode is the rehearsal, bit for bit
        td = policy(td)
        np.testing.assert_array_equal(td["action"].numpy(), a)
        assert float(td["expert", "rehearsal"]) == 1.0
        td = env.step(td)["next"]
    env.close()


def test_querying_the_same_state_twice_does_not_advance_playback():
    """TorchRL's Collector runs the policy once on the reset state while it sets up; playback must not skip ahead."""
    env = _env()
    controller = _rehearsal(env)
    policy = ExpertPolicy(controller, env)
    td = env.reset()
    first = policy(td.clone())["action"].clone()
    again = policy(td)
    assert float(again["expert", "rehearsal"]) == 1.0
    assert torch.equal(again["action"], first)
    td = env.step(again)["next"]
    assert float(policy(td)["expert", "rehearsal"]) == 1.0  # still on the rehearsal at the next step
    env.close()


def test_without_a_kept_rehearsal_the_planner_runs_live_and_deterministically():
    runs = []
    for _ in range(2):
        env = _env(seed=7)
        controller = _rehearsal(env, attempts=2, keep=lambda flags: False)
        runs.append(_run(env, ExpertPolicy(controller, env)))
        assert controller.tried == 2 and controller.playback is None
        env.close()
    (a0, which0, q0), (a1, _, _) = runs
    assert (which0 == 0).all()  # live
    np.testing.assert_array_equal(a0, a1)
    assert a0.std() > 0 and np.abs(q0[-1] - q0[0]).max() > 0


def test_divergence_from_the_rehearsal_hands_over_to_the_live_planner():
    env = _env()
    controller = _rehearsal(env)
    policy = ExpertPolicy(controller, env)
    td = env.reset()
    sim = get_sim(env)
    which = []
    for step in range(10):
        if step == 4:
            sim.data.qpos[0] += 1e-3  # a push the rehearsal did not see
        td = policy(td)
        which.append(float(td["expert", "rehearsal"]))
        td = env.step(td)["next"]
    assert which[:4] == [1.0] * 4 and which[4:] == [0.0] * 6
    env.close()


def test_pen_factory_wraps_the_planner_and_rejects_bad_settings():
    env = _env()
    expert = pen_expert_factory(samples=4, horizon=4, knots=2, iterations=1)("adroit/pen", env)
    assert isinstance(expert, Rehearsal) and expert.episode_steps == STEPS and expert.attempts == 3
    assert set(expert.extra_specs) == {"plan_cost", "holding", "rehearsal"}
    assert isinstance(pen_expert_factory(rehearsals=0, samples=4)("adroit/pen", env), PenMpcExpert)
    with pytest.raises(ValueError, match="attempts"):
        Rehearsal(expert.inner, episode_steps=STEPS, attempts=0)
    env.close()


def test_rehearsed_pen_expert_succeeds_on_a_fixed_seed_with_a_reduced_budget():
    """The second episode of seed 1000, 80 steps, 12 plans x 12 steps: the first rehearsal ends at the goal and the
    real episode, played back, ends there too (the env's own success flag)."""
    env = make_env("adroit/pen", observations=("agent_pos",), seed=1000, max_episode_steps=80)
    controller = pen_expert_factory(samples=12, horizon=12, knots=3, iterations=1)("adroit/pen", env)
    policy = ExpertPolicy(controller, env)
    env.reset()
    td = env.reset()  # the second episode
    success = []
    for _ in range(80):
        td = env.step(policy(td))
        success.append(bool(td["next", "success"]))
        td = td["next"]
    assert controller.attempt >= 1, "no rehearsal succeeded"
    assert success[-1] and sum(success) >= 5
    env.close()


@pytest.mark.slow
def test_rehearsed_pen_demos_end_at_the_goal_and_replay_to_the_same_states(tmp_path, monkeypatch):
    """Demo collection through a Collector with the rehearsing expert (reduced budget): the kept episode succeeds
    at its last step, and replaying its actions from its seed gives the same robot states."""
    from envs.demos import collect_demos
    from envs.experts import base

    base._load_builtin_experts()  # so the built-in registration cannot replace the reduced budget below
    monkeypatch.setitem(base._REGISTRY, "adroit/pen", pen_expert_factory(samples=12, horizon=12, knots=3,
                                                                         iterations=1))
    ds = collect_demos("adroit/pen", 1, seed=1000, env_kwargs={"observations": ("agent_pos",), "max_episode_steps": 80},
                       cache_dir=tmp_path, progress=False)
    episode = ds.episode(0)
    assert bool(episode["success"][-1])
    rows = ds.replay(0)
    assert torch.equal(rows["agent_pos"], episode["agent_pos"].as_subclass(torch.Tensor))
