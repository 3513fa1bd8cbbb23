"""ManiSkill3 tasks through make_env: specs, keys, camera geometry, view shifts and the user errors (real simulator,
tiny images).

The first picture a process renders with SAPIEN on a CPU Vulkan driver costs ~30-100 s (SAPIEN computes its BRDF
lookup table on the device); the module shares one env so that this happens once. Skipped only when ManiSkill is
not importable.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("mani_skill", reason="ManiSkill is not installed (scripts/install.sh installs it)")

from torchrl.envs.utils import check_env_specs

from common.camera_geometry import backproject_depth, orbit_pose, project_points
from envs import CameraSpec, get_sim, get_task, make_env
from envs.tasks import TaskUnavailableError, UnknownTaskError

torch.set_num_threads(1)
TASK = "maniskill/PickCube-v1"
HW = (48, 64)
N = 128
CUBE_HALF = 0.02  # PickCube's cube: 4 cm, resting on the table top (z = 0)


@pytest.fixture(scope="module")
def env():
    e = make_env(TASK, image_size=HW, num_points=N, seed=0,
                 cameras=[CameraSpec("base_camera"), CameraSpec("base_camera", azimuth_deg=40.0)])
    yield e
    e.close()


def _world(td: dict, view: int) -> torch.Tensor:
    return backproject_depth(td["depth"][view].double(), td["intrinsics"][view].double(),
                             td["extrinsics"][view].double())


def test_specs_keys_and_box(env):
    check_env_specs(env)
    td = env.rollout(3)
    task = get_task(TASK)
    assert td["pixels"].shape == (3, 2, *HW, 3) and td["pixels"].dtype == torch.uint8
    assert td["depth"].shape == (3, 2, *HW) and td["depth"].dtype == torch.float32
    assert td["intrinsics"].shape == (3, 2, 3, 3) and td["extrinsics"].shape == (3, 2, 4, 4)
    assert td["point_cloud"].shape == (3, N, 6) and td["agent_pos"].shape == (3, task.agent_pos_dim)
    assert td["episode_progress"][-1].item() == pytest.approx(2 / task.max_episode_steps)
    assert td["success"].dtype == torch.bool and td["next", "reward"].shape == (3, 1)
    lo, hi = (torch.as_tensor(b) for b in task.workspace_box)
    pc = td["point_cloud"][-1]
    assert ((pc[:, :3] >= lo - 1e-5) & (pc[:, :3] <= hi + 1e-5)).all()
    assert ((pc[:, 3:] >= 0) & (pc[:, 3:] <= 1)).all()
    assert env.instruction == task.instruction and (td["depth"] > 0).any()
    sim = get_sim(env)
    np.testing.assert_array_equal(td["next", "agent_pos"][-1].numpy(), sim.agent_pos())


def test_depth_matches_the_renderers_camera_frame_positions(env):
    """Back-projecting depth with K reproduces the renderer's own per-pixel camera-frame positions (to its 1 mm
    quantisation): principal point, focal length and the +0.5 pixel centres are right; half a pixel off would be
    ~5 mm here."""
    env.reset()
    base = env.base_env
    camera = base.renderer._sensor("base_camera").camera
    _, depth, k, _ = base.renderer.render("base_camera", base._view_pose(base.cameras[0]), base._fovy(base.cameras[0]))
    (position,) = camera.get_picture(["PositionSegmentation"])
    gl = position[0, ..., :3].double().numpy() / 1000.0
    cv = gl * np.array([1.0, -1.0, -1.0])
    pts = backproject_depth(torch.from_numpy(depth).double(), torch.from_numpy(k).double()).numpy()
    valid = depth > 0
    assert valid.mean() > 0.9
    assert np.abs(pts[valid] - cv[valid]).max() < 1.5e-3


def test_points_lie_on_the_cube_and_the_table(env):
    """World points from depth + matrices land on analytic surfaces: the faces of the cube (4 cm, yawed at random)
    and the table top (z = 0), in both views (the second one orbits 40 degrees around the workspace)."""
    td = env.reset()
    pose = get_sim(env).gym_env.cube.pose.to_transformation_matrix()[0].double().numpy()
    cube = pose[:3, 3]
    for view in range(2):
        pts = _world(td, view).reshape(-1, 3).numpy()
        local = (pts - cube) @ pose[:3, :3]  # in the cube's frame
        on_cube = np.all(np.abs(local) < CUBE_HALF + 3e-3, axis=1)
        assert on_cube.sum() >= 3, f"view {view}: the cube is not seen"
        off_face = np.abs(np.abs(local[on_cube]).max(axis=1) - CUBE_HALF)  # depth is quantised to 1 mm
        assert np.median(off_face) < 1e-3 and off_face.max() < 3e-3, f"view {view}: points off the cube's faces"
        table = (np.linalg.norm(pts[:, :2] - cube[:2], axis=1) > 0.06) & np.all(np.abs(pts[:, :2]) < 0.3, axis=1)
        table &= pts[:, 2] < 0.02
        assert table.sum() > 100 and np.abs(pts[table, 2]).max() < 2e-3
        uv, z = project_points(torch.from_numpy(cube[None]).float(), td["intrinsics"][view], td["extrinsics"][view])
        assert z.item() > 0 and 0 <= uv[0, 0] < HW[1] and 0 <= uv[0, 1] < HW[0]


def test_pickcubes_hidden_goal_is_seen_and_goals_end_agent_pos(env):
    """ManiSkill hides PickCube's goal sphere (2.5 cm) from its own sensor cameras; rl4d's cameras show it (the
    nearest depth point of the orbited view lies on the sphere's surface), but it is small in the cloud, so its
    position ends ``agent_pos``; so does PushCube's flat disc (cut out of the cloud). Both move with the seed."""
    env.set_next_episode_seed(3)
    td = env.reset()
    goal = get_sim(env).gym_env.goal_site.pose.p[0].double().numpy()
    assert goal[2] > 0.1  # in the air, away from the table and the resting cube
    for view in range(2):
        nearest = np.linalg.norm(_world(td, view).reshape(-1, 3).numpy() - goal, axis=1).min()
        assert nearest < 0.027 or view == 0, f"view {view} does not see the goal sphere ({nearest:.3f} m)"
    np.testing.assert_allclose(td["agent_pos"][-3:].double().numpy(), goal, atol=1e-6)
    assert get_task(TASK).agent_pos_dim == 12 and get_task("maniskill/StackCube-v1").agent_pos_dim == 9
    push = make_env("maniskill/PushCube-v1", image_size=HW, num_points=N, observations=("agent_pos",), seed=0)
    try:
        goals = []
        for seed in (3, 4):
            push.set_next_episode_seed(seed)
            state = push.reset()["agent_pos"]
            assert state.shape == (12,)
            goals.append(get_sim(push).gym_env.goal_region.pose.p[0].double().numpy())
            np.testing.assert_allclose(state[-3:].double().numpy(), goals[-1], atol=1e-6)
        assert np.linalg.norm(goals[0] - goals[1]) > 1e-3
    finally:
        push.close()


def test_point_cloud_equals_the_transform_chain(env):
    """The in-step cloud is the public DepthToPointCloud -> Crop -> FPS chain on the same frames, bit for bit."""
    from envs.transforms import CropPointCloud, DepthToPointCloud, FarthestPointSample

    td = env.reset()
    dense = td.clone()
    for transform in (DepthToPointCloud(), CropPointCloud(*env.task.workspace_box), FarthestPointSample(N)):
        dense = transform(dense)
    assert torch.equal(td["point_cloud"], dense["point_cloud"])


def test_camera_shift_and_seeding(env):
    td = env.reset()
    center = env.task.workspace_center
    expected = orbit_pose(td["extrinsics"][0].numpy(), center, azimuth_deg=40.0)
    np.testing.assert_allclose(td["extrinsics"][1].numpy(), expected, atol=1e-5)
    env.set_camera_shift(azimuth_deg=-25.0, elevation_deg=10.0, camera_index=1)
    env.set_next_episode_seed(7)
    shifted = env.reset()
    expected = orbit_pose(td["extrinsics"][0].numpy(), center, azimuth_deg=-25.0, elevation_deg=10.0)
    np.testing.assert_allclose(shifted["extrinsics"][1].numpy(), expected, atol=1e-5)
    env.set_next_episode_seed(7)
    again = env.reset()
    torch.testing.assert_close(again["agent_pos"], shifted["agent_pos"])
    torch.testing.assert_close(again["depth"], shifted["depth"])
    with pytest.raises(ValueError):
        env.set_camera_shift(elevation_deg=120.0, camera_index=1)
    with pytest.raises(IndexError):
        env.set_camera_shift(azimuth_deg=5.0, camera_index=2)
    env.set_camera_shift(azimuth_deg=40.0, elevation_deg=0.0, camera_index=1)  # back to the fixture's views


def test_action_scaling_round_trip(env):
    sim = get_sim(env)
    a = np.linspace(-1.0, 1.0, env.task.action_dim)
    np.testing.assert_allclose(sim.from_env_action(sim.to_env_action(a)), a, atol=1e-12)
    np.testing.assert_allclose(sim.to_env_action(-np.ones_like(a)), sim.action_low)


def test_wrist_camera_rides_on_the_robot():
    env = make_env("maniskill/StackCube-v1", cameras=["base_camera", "hand_camera"], image_size=(24, 32),
                   num_points=64, seed=0, observations=("agent_pos", "depth", "extrinsics", "point_cloud"))
    try:
        check_env_specs(env)
        td = env.rollout(2)
        assert td["depth"].shape == (2, 2, 24, 32) and not torch.equal(td["extrinsics"][0, 0], td["extrinsics"][0, 1])
        with pytest.raises(ValueError, match="rides on the robot"):
            env.set_camera_shift(azimuth_deg=10.0, camera_index=1)
    finally:
        env.close()


def test_user_errors_name_the_task_and_the_reason():
    with pytest.raises(UnknownTaskError, match="PickCub-v1.*Did you mean"):
        make_env("maniskill/PickCub-v1")
    with pytest.raises(TaskUnavailableError, match="PickSingleYCB-v1.*ycb"):
        make_env("maniskill/PickSingleYCB-v1")
    from envs.maniskill_sim import missing_assets

    assert missing_assets("PickSingleYCB-v1") == ["ycb"] and missing_assets("PickCube-v1") == []
    with pytest.raises(ValueError, match="sim_backend"):
        make_env("maniskill/PickCube-v1", sim_backend="warp")
    with pytest.raises(ValueError, match="ManiSkill option"):
        make_env("metaworld/reach-v3", sim_backend="physx_cpu")


@pytest.mark.slow
def test_no_vulkan_device_is_one_clear_error():
    code = ("from envs import make_env\n"
            "from envs.tasks import TaskUnavailableError\n"
            "try:\n    make_env('maniskill/PickCube-v1', observations=('agent_pos',))\n"
            "except TaskUnavailableError as err:\n    print('ERROR:', err)\n")
    env = {**os.environ, "VK_ICD_FILENAMES": "/nonexistent/icd.json", "VK_DRIVER_FILES": "/nonexistent/icd.json"}
    out = subprocess.run([sys.executable, "-c", code], check=False, env=env, capture_output=True, text=True,
                         timeout=600)
    message = out.stdout + out.stderr
    assert "ERROR:" in out.stdout and "Vulkan" in out.stdout and "install_vulkan.sh" in out.stdout, message
