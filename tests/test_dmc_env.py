"""dm_control tasks through make_env, on the real simulator at tiny sizes: specs and keys, depth + matrices that
land on analytic surfaces, camera shifts, seeding, one clear error for unknown names, and a scripted expert."""

import mujoco
import numpy as np
import pytest
import torch
from test_camera_geometry import _segmentation, _world_points
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from envs import get_sim, list_tasks, make_env
from envs.experts import make_expert
from envs.tasks import UnknownTaskError, get_task

torch.set_num_threads(1)
HW = (64, 80)


def _geom_pixels(env, td, name: str) -> torch.Tensor:
    m = get_sim(env).model
    seg = _segmentation(env, td)
    return torch.from_numpy((seg[..., 0] == m.geom(name).id) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)))


def test_specs_keys_box_and_seeding():
    assert {"dmc/reacher-easy", "dmc/cartpole-swingup", "dmc/ball_in_cup-catch"} <= set(list_tasks("dmc"))
    env = make_env("dmc/finger-turn_easy", image_size=(32, 40), num_points=64, seed=3)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "pixels"].shape == (3, 32, 40, 3) and td["next", "pixels"].dtype == torch.uint8
    assert td["next", "agent_pos"].shape == (3, 4) and td["next", "point_cloud"].shape == (3, 64, 6)
    assert td["next", "success"].dtype == torch.bool and env.instruction == env.task.instruction
    lo, hi = (torch.from_numpy(b) for b in env.task.workspace_box)
    xyz = td["next", "point_cloud"][..., :3]
    assert ((xyz >= lo) & (xyz <= hi)).all()
    # agent_pos is the actuated joints' qpos then qvel, nothing of the spinner or the target.
    sim = get_sim(env)
    named, joints = sim.physics.named.data, ["proximal", "distal"]
    expected = torch.tensor(np.concatenate([named.qpos[joints], named.qvel[joints]]), dtype=torch.float32)
    assert torch.allclose(td["next", "agent_pos"][-1], expected)
    # Replaying an episode seed replays its initial state.
    first = env.reset()
    env.base_env.set_next_episode_seed(sim.episode_seed)
    assert torch.equal(env.reset()["agent_pos"], first["agent_pos"])
    env.close()


def test_depth_and_matrices_land_on_the_target_sphere_and_the_ground():
    env = make_env("dmc/reacher-easy", image_size=HW, observations=("depth", "intrinsics", "extrinsics"), seed=0)
    td = env.reset()
    m, d = get_sim(env).model, get_sim(env).data
    points = _world_points(td)
    target = _geom_pixels(env, td, "target")
    assert target.sum() >= 20
    radius = np.linalg.norm(points[target].numpy() - d.geom_xpos[m.geom("target").id], axis=-1)
    assert np.abs(radius - m.geom_size[m.geom("target").id, 0]).max() < 1e-3  # 1 mm
    ground = _geom_pixels(env, td, "ground")
    assert ground.sum() > 1000 and np.abs(points[ground][:, 2].numpy()).max() < 1e-3
    env.close()


def test_camera_shift_orbits_the_side_camera():
    env = make_env("dmc/cartpole-swingup", image_size=(32, 32), observations=("depth", "intrinsics", "extrinsics"))
    before = env.reset()["extrinsics"].double()
    env.set_camera_shift(azimuth_deg=30.0, elevation_deg=10.0)
    after = env.reset()["extrinsics"].double()
    centre = torch.from_numpy(env.task.workspace_center)
    assert not torch.allclose(before, after)
    assert torch.linalg.norm(after[:3, 3] - centre) == pytest.approx(float(torch.linalg.norm(before[:3, 3] - centre)))
    assert after[2, 3] > before[2, 3]  # higher after a positive elevation
    with pytest.raises(ValueError):
        env.set_camera_shift(elevation_deg=120.0)
    env.close()


def test_unknown_domain_or_task_is_one_clear_error():
    with pytest.raises(UnknownTaskError, match="exists but rl4d has no workspace box") as known:
        get_task("dmc/walker-walk")
    assert "dmc/reacher-easy" in str(known.value) and "\n" not in str(known.value)
    with pytest.raises(UnknownTaskError, match="unknown dm_control task 'dmc/cup-catch'.*ball_in_cup-catch"):
        make_env("dmc/cup-catch")


def test_reacher_expert_reaches_and_holds_the_target():
    env = make_env("dmc/reacher-hard", observations=("agent_pos",), seed=7, max_episode_steps=80)
    policy = make_expert("dmc/reacher-hard", env)
    collector = Collector(env, policy, frames_per_batch=80, total_frames=160, auto_register_policy_transforms=False)
    finals = [bool(batch["next", "success"].reshape(-1)[-1]) for batch in collector]
    collector.shutdown()
    env.close()
    assert finals == [True, True]
