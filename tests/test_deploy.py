"""Deploying a policy (agents/deploy.py, recipes/serve_policy.py): act() from raw camera data gives the evaluator's
actions exactly, keeps the history and the action queue, and rejects bad observations with one clear line."""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch
from torchrl.envs import InitTracker, SerialEnv, TransformedEnv

from agents.deploy import DeployedPolicy
from agents.dp3 import DP3Config, make_dp3_agent
from agents.receding_horizon import RecedingHorizonPolicy
from envs import make_env

torch.set_num_threads(1)
TASK = "metaworld/reach-v3"
ENV_KW = {"image_size": (24, 24), "num_points": 64}
POLICY_KEYS = ("agent_pos", "point_cloud", "episode_progress")
CAMERA = ("depth", "intrinsics", "extrinsics", "pixels")


def _policy(shapes):
    cfg = DP3Config.quick(down_dims=(16, 32, 64), clock_key="episode_progress")
    policy, _ = make_dp3_agent(cfg, shapes, 4)
    g = torch.Generator().manual_seed(0)
    fake = {"action": torch.rand(50, 4, generator=g) * 2 - 1, "agent_pos": torch.randn(50, shapes["agent_pos"][0],
            generator=g), "point_cloud": torch.randn(50, *shapes["point_cloud"], generator=g),
            "episode_progress": torch.rand(50, 1, generator=g)}
    return policy.fit_normalizers(fake).eval()


@pytest.fixture(scope="module")
def rollout():
    """12 steps of the evaluator's execution (SerialEnv + InitTracker + RecedingHorizonPolicy, seed 0)."""
    factory = functools.partial(make_env, TASK, observations=POLICY_KEYS + CAMERA, **ENV_KW)
    env = TransformedEnv(SerialEnv(1, factory), InitTracker())
    spec = env.observation_spec
    shapes = {k: tuple(spec[k].shape[1:]) for k in POLICY_KEYS}
    policy = _policy(shapes)
    runner = RecedingHorizonPolicy.from_policy(policy, generator=torch.Generator().manual_seed(0))
    env.set_seed(3)
    with torch.no_grad():
        td = env.rollout(12, runner, break_when_any_done=False)
    cloud = make_env(TASK, observations=POLICY_KEYS, **ENV_KW)
    yield policy, shapes, td[0], cloud.point_cloud, int(cloud.max_episode_steps)
    env.close()
    cloud.close()


def test_act_from_raw_camera_data_reproduces_the_evaluators_actions(rollout):
    policy, shapes, td, cloud_fn, max_steps = rollout
    calls = []
    predict = policy.predict_action
    policy.predict_action = lambda *a, **kw: calls.append(1) or predict(*a, **kw)
    try:
        deployed = DeployedPolicy(policy, shapes, point_cloud_fn=cloud_fn, max_episode_steps=max_steps, seed=0)
        runner_actions = [deployed.act({k: td[t][k].numpy() for k in ("agent_pos", *CAMERA)}) for t in range(12)]
    finally:
        del policy.predict_action
    np.testing.assert_array_equal(np.stack(runner_actions), td["action"].numpy())
    assert len(calls) == -(-12 // policy.n_action_steps)  # one plan per Ta ticks: the action queue works
    # the clock and the cloud were built as the env builds them
    np.testing.assert_array_equal(deployed._observation({k: td[11][k].numpy() for k in ("agent_pos", *CAMERA)})
                                  ["point_cloud"][0].numpy(), td[11]["point_cloud"].numpy())


def test_reset_forgets_history_and_queue_and_the_same_seed_repeats(rollout):
    policy, shapes, td, _, max_steps = rollout
    obs = [{k: td[t][k].numpy() for k in POLICY_KEYS} for t in range(6)]
    a = DeployedPolicy(policy, shapes, max_episode_steps=max_steps, seed=1)
    first = [a.act(o) for o in obs]
    b = DeployedPolicy(policy, shapes, max_episode_steps=max_steps, seed=1)
    np.testing.assert_array_equal(np.stack([b.act(o) for o in obs]), np.stack(first))
    a.reset()
    again = [a.act(o) for o in obs]  # new noise (the generator runs on), but a fresh plan at tick 0
    assert a._steps == 6 and not np.array_equal(np.stack(again), np.stack(first))
    assert all(x.shape == (4,) and x.dtype == np.float32 for x in again)


def test_bad_observations_are_one_clear_error(rollout):
    policy, shapes, td, cloud_fn, max_steps = rollout
    deployed = DeployedPolicy(policy, shapes, point_cloud_fn=cloud_fn, max_episode_steps=max_steps)
    good = {k: td[0][k].numpy() for k in POLICY_KEYS}
    with pytest.raises(KeyError, match=r"'point_cloud' \(or depth, intrinsics, extrinsics to build it\) is missing"):
        deployed.act({"agent_pos": good["agent_pos"]})
    with pytest.raises(ValueError, match=r"'agent_pos' has shape \(3,\); the policy was trained on"):
        deployed.act({**good, "agent_pos": good["agent_pos"][:3]})
    nan = good["agent_pos"].copy()
    nan[0] = np.nan
    with pytest.raises(ValueError, match="'agent_pos' holds NaN"):
        deployed.act({**good, "agent_pos": nan})
    assert deployed._state is None  # nothing was half-updated by the refused calls



@pytest.mark.slow
def test_load_policy_and_serve_a_trained_run(capsys, tiny_dp3_run):
    from agents import load_policy  # the package-level export
    from recipes import serve_policy

    run = tiny_dp3_run[0]
    deployed = load_policy(run)
    assert deployed.config.agent == "dp3" and deployed.point_cloud_fn is not None
    assert deployed.max_episode_steps > 0 and json.loads((run / "config.json").read_text())["agent"] == "dp3"
    checkpoint = max((run / "checkpoints").glob("step_*"))
    assert load_policy(checkpoint).config.task == deployed.config.task
    summary = serve_policy.main([str(run), "--max_steps", "8", "--rate_hz", "1000"])
    out = capsys.readouterr().out
    assert "latency per planned chunk" in out and "episode 0 (seed 0)" in out
    assert summary["episodes"] == 1 and summary["chunk_latency_ms_median"] > 0
