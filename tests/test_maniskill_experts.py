"""ManiSkill motion-planning experts through rl4d's expert interface, and demonstrations collected with them (real
simulator and planner). Skipped only when ManiSkill is not importable."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("mani_skill", reason="ManiSkill is not installed (scripts/install.sh installs it)")

from torchrl.collectors import Collector

from envs import get_sim, make_env
from envs.demos import collect_demos
from envs.experts import make_expert, registered_experts
from envs.experts.maniskill import SOLUTIONS, MotionPlanningController, _solver
from envs.tasks import TaskUnavailableError

torch.set_num_threads(1)
TASK = "maniskill/PickCube-v1"


def test_experts_are_registered_and_need_numpy_below_2(monkeypatch):
    assert set(SOLUTIONS) <= set(registered_experts())
    monkeypatch.setattr(np, "__version__", "2.1.0")
    with pytest.raises(TaskUnavailableError, match="numpy<2"):
        _solver("solvePickCube")


@pytest.mark.slow
def test_pick_cube_expert_succeeds_through_a_collector():
    env = make_env(TASK, observations=("agent_pos",), seed=1000)
    policy = make_expert(TASK, env)
    steps = env.task.max_episode_steps
    collector = Collector(env, policy, frames_per_batch=steps, total_frames=2 * steps,
                          auto_register_policy_transforms=False)
    try:
        finals = [bool(batch["next", "success"].reshape(-1)[-1]) for batch in collector]
    finally:
        collector.shutdown()
        env.close()
    assert finals == [True, True]
    assert isinstance(policy.controller, MotionPlanningController) and policy.controller.finished


@pytest.mark.slow
def test_demos_cache_every_observation_and_replay(tmp_path):
    kwargs = {"image_size": (16, 16), "num_points": 32}
    demos = collect_demos(TASK, num_episodes=1, seed=3, env_kwargs=kwargs, cache_dir=tmp_path, progress=False)
    rows = demos.episode(0)
    for key in ("agent_pos", "episode_progress", "pixels", "depth", "point_cloud", "intrinsics", "extrinsics",
                "action", "success"):
        assert key in rows.keys(), key  # noqa: SIM118 - a TensorDict has no `in`
    assert rows["pixels"].shape[1:] == (16, 16, 3) and rows["point_cloud"].shape[1:] == (32, 6)
    assert bool(rows["success"][-1]) and (rows["action"].abs() <= 1).all()
    assert collect_demos(TASK, num_episodes=1, seed=3, env_kwargs=kwargs, cache_dir=tmp_path).path == demos.path
    replayed = demos.replay(0, env_kwargs={"observations": ("agent_pos",)})
    torch.testing.assert_close(replayed["agent_pos"], rows["agent_pos"].as_subclass(torch.Tensor),
                               atol=1e-3, rtol=0)


def test_controller_holds_the_pose_when_the_solution_ends_at_once():
    env = make_env(TASK, observations=("agent_pos",), seed=0)
    try:
        controller = MotionPlanningController(lambda stepped, seed=None, debug=False, vis=False: -1)
        env.reset()
        sim = get_sim(env)
        controller.reset(sim, 0)
        first = controller.act(sim)
        assert controller.finished and first.shape == (env.task.action_dim,)
        np.testing.assert_allclose(sim.to_env_action(first)[:7], sim.agent_pos()[:7], atol=1e-5)
        np.testing.assert_array_equal(controller.act(sim), first)
    finally:
        env.close()
