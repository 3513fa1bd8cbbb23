"""make_env builds spec-correct TorchRL envs for Adroit and MetaWorld (real simulators, tiny images)."""

import os

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from envs import CameraSpec, get_sim, get_task, list_tasks, make_env

torch.set_num_threads(1)

TASKS = [
    "adroit/door",
    "adroit/hammer",
    "adroit/pen",
    "adroit/relocate",
    "metaworld/button-press-v3",
    "metaworld/reach-v3",
    "metaworld/drawer-open-v3",
    "metaworld/door-open-v3",
]
HW = (24, 32)
N = 64


def _check_shapes(td, task, views):
    lead = () if views == 1 else (views,)
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].shape[-4 + (views == 1):] == (*lead, *HW, 3)
    assert td["depth"].dtype == torch.float32 and td["depth"].shape[-3 + (views == 1):] == (*lead, *HW)
    assert td["intrinsics"].shape[-3 + (views == 1):] == (*lead, 3, 3)
    assert td["extrinsics"].shape[-3 + (views == 1):] == (*lead, 4, 4)
    assert td["point_cloud"].shape[-2:] == (N, 6) and td["point_cloud"].dtype == torch.float32
    assert td["agent_pos"].shape[-1] == task.agent_pos_dim and td["agent_pos"].dtype == torch.float32
    assert td["success"].dtype == torch.bool and td["success"].shape[-1] == 1
    assert td["next", "reward"].dtype == torch.float32 and td["next", "reward"].shape[-1] == 1
    assert "point_cloud_mask" not in td.keys()


@pytest.mark.parametrize("name", TASKS)
def test_specs_one_camera(name):
    env = make_env(name, image_size=HW, num_points=N, seed=0)
    try:
        check_env_specs(env)
        td = env.rollout(3)
        _check_shapes(td, get_task(name), 1)
        pc = td["point_cloud"][-1]
        lo, hi = (torch.as_tensor(b) for b in get_task(name).workspace_box)
        assert ((pc[:, :3] >= lo - 1e-5) & (pc[:, :3] <= hi + 1e-5)).all(), "points outside the workspace box"
        assert (td["depth"] >= 0).all() and (td["depth"] > 0).any()
        assert isinstance(env.instruction, str) and env.instruction and env.task.name == name
    finally:
        env.close()


@pytest.mark.parametrize("name,cams", [("adroit/door", ["fixed", "vil_camera"]), ("metaworld/reach-v3", ["corner2", "topview"])])
def test_specs_two_cameras(name, cams):
    env = make_env(name, cameras=cams, image_size=HW, num_points=N, seed=0)
    try:
        check_env_specs(env)
        td = env.rollout(2)
        _check_shapes(td, get_task(name), 2)
        assert not torch.equal(td["extrinsics"][0, 0], td["extrinsics"][0, 1])
    finally:
        env.close()


def test_registry():
    assert list_tasks("adroit") == ["adroit/door", "adroit/hammer", "adroit/pen", "adroit/relocate"]
    assert len(list_tasks("metaworld")) == 50
    assert get_task("door-open-v3").name == "metaworld/door-open-v3"
    with pytest.raises(KeyError, match="list_tasks"):
        get_task("adroit/dor")
    with pytest.raises(KeyError, match="adroit/door"):
        make_env("adroit/dor")
    with pytest.raises(ValueError, match="suite"):
        list_tasks("robosuite")


def test_bad_arguments():
    with pytest.raises(KeyError, match="vil_camera"):
        make_env("adroit/door", cameras="no_such_camera", image_size=HW)
    with pytest.raises(ValueError, match="observation"):
        make_env("adroit/door", observations=("agent_pos", "rgb"))
    with pytest.raises(ValueError, match="distance_scale"):
        CameraSpec("fixed", distance_scale=-1.0)
    with pytest.raises(ValueError, match="elevation"):
        make_env("adroit/door", cameras=CameraSpec("fixed", elevation_deg=80.0), image_size=HW)


def test_seeding_and_sim_handle():
    def initial(seed, name):
        env = make_env(name, image_size=HW, num_points=N, seed=seed)
        sim = get_sim(env)
        starts = []
        for _ in range(2):
            td = env.reset()
            starts.append((sim.data.xpos.copy(), td["point_cloud"].clone(), sim.episode_index, sim.episode_seed))
        env.close()
        return starts

    for name in ["adroit/door", "metaworld/reach-v3"]:
        a, b, c = initial(5, name), initial(5, name), initial(6, name)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x[0], y[0])
            torch.testing.assert_close(x[1], y[1])
        assert [s[2] for s in a] == [0, 1]
        assert not np.allclose(a[0][0], a[1][0]), f"{name}: consecutive resets gave the same initial state"
        assert not np.allclose(a[0][0], c[0][0]), f"{name}: different seeds gave the same initial state"


def test_replay_episode_seed_and_sim_attributes():
    env = make_env("adroit/relocate", observations=("agent_pos",), seed=1)
    sim = env.base_env.sim
    assert sim.gym_env.model is sim.model and sim.data is sim.gym_env.data
    env.reset()
    seed, qpos = sim.episode_seed, sim.data.qpos.copy()
    env.reset()
    env.base_env.set_next_episode_seed(seed)
    env.reset()
    np.testing.assert_array_equal(qpos, sim.data.qpos)
    env.close()


def test_observation_subsets_and_truncation():
    env = make_env("metaworld/button-press-v3", observations=("agent_pos",), max_episode_steps=3, seed=0)
    td = env.rollout(10, break_when_any_done=True)
    assert set(td.keys()) >= {"agent_pos", "success"} and "pixels" not in td.keys()
    assert td.shape == (3,) and td["next", "truncated"][-1].item() and not td["next", "terminated"].any()
    assert env.base_env.renderer is None  # state-only: no rendering at all
    env.close()
    env = make_env("metaworld/button-press-v3", observations=("agent_pos", "episode_progress"), max_episode_steps=4,
                   seed=0)
    td = env.rollout(10, break_when_any_done=True)
    progress = torch.cat([td["episode_progress"], td["next", "episode_progress"][-1:]]).squeeze(-1)
    assert torch.allclose(progress, torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]))  # the agent's clock, 0 at reset
    check_env_specs(env)
    env.close()
    env = make_env("adroit/pen", observations=("point_cloud",), point_cloud_rgb=False, num_points=N, image_size=HW)
    td = env.reset()
    assert td["point_cloud"].shape == (N, 3)
    assert not ({"pixels", "depth", "intrinsics", "extrinsics"} & set(td.keys()))
    check_env_specs(env)
    env.close()


@pytest.mark.parametrize(
    "name,cams", [("adroit/pen", None), ("adroit/door", ["fixed", "vil_camera"]), ("metaworld/reach-v3", None)]
)
def test_fused_point_cloud_equals_transform_chain(name, cams):
    """make_env's fused in-step point cloud is bit-identical to the public Transform chain on the same frames."""
    from envs.transforms import CropPointCloud, DepthToPointCloud, FarthestPointSample

    env = make_env(name, cameras=cams, image_size=(40, 48), num_points=N, seed=3)
    keys = ("pixels", "depth", "intrinsics", "extrinsics")
    ref = make_env(name, cameras=cams, image_size=(40, 48), observations=keys, seed=3)
    chain = [DepthToPointCloud(), CropPointCloud(*env.task.workspace_box), FarthestPointSample(N)]
    try:
        torch.manual_seed(0)
        actions = env.action_spec.rand((4,))
        td, td_ref = env.reset(), ref.reset()
        for t in range(4):
            dense = td_ref.clone()
            for tr in chain:
                dense = tr(dense)
            assert torch.equal(td["point_cloud"], dense["point_cloud"]), f"step {t}"
            for k in keys:
                assert torch.equal(td[k], td_ref[k])
            td["action"], td_ref["action"] = actions[t], actions[t]
            td, td_ref = env.step(td)["next"], ref.step(td_ref)["next"]
    finally:
        env.close()
        ref.close()


def test_transform_chain_as_a_transformed_env_matches_make_env():
    """The public transforms wrap an env the TorchRL way (TransformedEnv + Compose, moved with ``.to``), pass the
    spec check and give make_env's point cloud. (A hook named like ``nn.Module._apply`` once broke ``.to``.)"""
    from torchrl.envs import Compose, TransformedEnv

    from envs.transforms import CropPointCloud, DepthToPointCloud, FarthestPointSample

    name, hw = "metaworld/reach-v3", (40, 48)
    env = make_env(name, image_size=hw, num_points=N, seed=5)
    base = make_env(name, image_size=hw, observations=("agent_pos", "pixels", "depth", "intrinsics", "extrinsics"),
                    seed=5).base_env
    chained = TransformedEnv(base, Compose(DepthToPointCloud(), CropPointCloud(*env.task.workspace_box),
                                           FarthestPointSample(N))).to("cpu")
    try:
        td, td_chain = env.reset(), chained.reset()
        assert torch.equal(td["point_cloud"], td_chain["point_cloud"])
        td["action"] = td_chain["action"] = env.action_spec.zero()
        assert torch.equal(env.step(td)["next", "point_cloud"], chained.step(td_chain)["next", "point_cloud"])
        check_env_specs(chained)  # after the comparison: its rollout moves on to later episodes
    finally:
        env.close()
        chained.close()


def test_envs_left_open_exit_without_egl_errors():
    """A script that never closes its envs exits cleanly: open GL contexts are freed before EGL shuts down."""
    import subprocess
    import sys

    code = ("from envs import make_env\n"
            "envs = [make_env('adroit/door', image_size=(16, 16), seed=0) for _ in range(2)]\n"
            "envs[0].reset()\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "MUJOCO_GL": "egl"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "EGL" not in proc.stderr and "Exception ignored" not in proc.stderr, proc.stderr[-2000:]
