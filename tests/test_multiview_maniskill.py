"""Multi-view pretraining data from ManiSkill scenes (real SAPIEN, tiny: 2 states x 2 views at 32x32).

One test function: a process's first SAPIEN picture costs 25-70 s on a CPU Vulkan driver (BRDF lookup table), so
every check shares it. Skipped only when ManiSkill is not importable.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

pytest.importorskip("mani_skill", reason="ManiSkill is not installed (scripts/install.sh installs it)")

from common.camera_geometry import backproject_depth, project_points
from envs import CameraSpec, get_task, make_env
from envs.demos import collect_demos
from envs.multiview_data import build_multiview_dataset, default_camera_ranges, make_multiview_renderer
from envs.multiview_maniskill import ManiSkillMultiViewRenderer

torch.set_num_threads(1)
TASK = "maniskill/PickCube-v1"
SIZE = (32, 32)
# seed 3 picks steps 7 and 17 of the one demo episode: early states keep the replays below short
ARGS = {"num_states": 2, "views_per_state": 2, "image_size": SIZE, "seed": 3, "progress": False}
TABLE_MM = 0.003  # the table top is z = 0; depth is quantised to 1 mm


def _depth_at(depth: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """z-depth of ``depth [H, W]`` at continuous pixel coords ``uv [P, 2]``, bilinear in 1/depth (exact on a
    plane such as the table, unlike a nearest-pixel lookup where a pixel spans centimetres); NaN off the image or
    where a neighbour has no depth."""
    h, w = depth.shape
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = x.floor().long(), y.floor().long()
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0 = x0.clamp(0, w - 2), y0.clamp(0, h - 2)
    n = torch.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], -1)
    ok &= (n > 0).all(-1)
    inv = 1.0 / n.clamp_min(1e-6)
    fx, fy = x - x0, y - y0
    val = inv[:, 0] * (1 - fx) * (1 - fy) + inv[:, 1] * fx * (1 - fy) + inv[:, 2] * (1 - fx) * fy + inv[:, 3] * fx * fy
    return torch.where(ok, 1.0 / val, torch.nan)


def _table_points(depth, k, pose) -> torch.Tensor:
    """World points ``[P, 3]`` of one view's pixels that see the table top (z = 0, inside the table's extent)."""
    pts = backproject_depth(depth, k, pose).reshape(-1, 3)[depth.reshape(-1) > 0]
    return pts[(pts[:, 2].abs() < TABLE_MM) & (pts[:, :2].abs() < 0.5).all(-1)]


def _table_disagreement(td, s: int) -> torch.Tensor:
    """For view 0's table points of state ``s`` that land on view 1's image: their depth in view 1 minus what view 1
    measured there (metres; positive where the robot or the cube hides the table from view 1)."""
    depth, k, pose = (td[key][s].clone().double() for key in ("depth", "intrinsics", "extrinsics"))
    pts = _table_points(depth[0], k[0], pose[0])
    uv, z = project_points(pts, k[1], pose[1])
    seen = _depth_at(depth[1], uv)
    ok = (z > 0) & ~seen.isnan()
    return z[ok] - seen[ok]


@pytest.mark.slow
def test_maniskill_multiview_data(tmp_path):
    """Shapes and dtypes; the replayed states render as make_env renders them (the default pose = make_env's
    observation, a stored random view = make_env with that pose as camera override); the two views of a state
    agree on where the table is; a second build reuses the cache."""
    start = time.perf_counter()
    demos = collect_demos(TASK, num_episodes=1, seed=0, env_kwargs={"observations": ("agent_pos",)},
                          cache_dir=tmp_path, progress=False)
    ds = build_multiview_dataset(TASK, demos=demos, cache_dir=tmp_path, **ARGS)
    td = ds.tensors
    s, v, (h, w) = 2, 2, SIZE
    assert tuple(td.batch_size) == (s, v) and td["step"][:, 0].tolist() == [7, 17]
    assert td["rgb"].dtype == torch.uint8 and tuple(td["rgb"].shape) == (s, v, h, w, 3)
    assert td["depth"].dtype == torch.float32 and tuple(td["depth"].shape) == (s, v, h, w)
    assert tuple(td["intrinsics"].shape) == (s, v, 3, 3) and tuple(td["extrinsics"].shape) == (s, v, 4, 4)
    assert td["agent_pos"].shape == (s, v, get_task(TASK).agent_pos_dim) and td["episode"].dtype == torch.int64
    assert (td["depth"] > 0).float().mean() > 0.75 and td["rgb"].float().std() > 10  # the scene fills the views
    assert torch.equal(td["agent_pos"][:, 0], demos.episode(0)["agent_pos"][[7, 17]].as_subclass(torch.Tensor))
    ranges = default_camera_ranges(TASK)
    target = torch.tensor(ranges.target, dtype=torch.float32)
    offset = target - td["extrinsics"][..., :3, 3]
    axis_cos = (offset / offset.norm(dim=-1, keepdim=True) * td["extrinsics"][..., :3, 2]).sum(-1)
    assert torch.allclose(axis_cos, torch.ones_like(axis_cos), atol=1e-5)  # every camera looks at the target
    assert not torch.equal(td["extrinsics"][:, 0], td["extrinsics"][:, 1])

    # geometry: both views of each state put the table top at z = 0 and agree on where it is
    for state in range(s):
        for view in range(v):
            k, pose = td["intrinsics"][state, view].double(), td["extrinsics"][state, view].double()
            assert _table_points(td["depth"][state, view].double(), k, pose).shape[0] > 100, (state, view)
        diff = _table_disagreement(td, state)
        agree = diff.abs() < 5e-3  # measured: 92-95 % of the points, median 0.3 mm
        assert diff.numel() > 100 and agree.float().mean() > 0.8 and diff[agree].abs().median() < 1e-3, state
        assert (diff < -0.02).float().mean() < 0.02, state  # nothing lands in front of what view 1 sees
    shifted = td.clone()
    shifted["extrinsics"][0, 1, :3, 3] += 0.05 * shifted["extrinsics"][0, 1, :3, 2]  # negative control: 5 cm off
    diff = _table_disagreement(shifted, 0)
    assert (diff.abs() < 5e-3).float().mean() < 0.2 and (diff < -0.02).float().mean() > 0.5

    # equality with make_env: replay to the first stored state with the default camera and the stored view 1
    stored_pose = td["extrinsics"][0, 1].clone().numpy()
    default = get_task(TASK).default_camera
    env = make_env(TASK, cameras=[CameraSpec(default), CameraSpec(default, pose=stored_pose)], image_size=SIZE,
                   observations=("pixels", "depth", "intrinsics", "extrinsics", "agent_pos"), seed=0)
    try:
        env.base_env.set_next_episode_seed(demos.episode_seeds[0])
        obs = env.reset()
        for a in demos.actions(0)[:7]:
            obs.set("action", a)
            obs = env.step(obs)["next"]
        renderer = make_multiview_renderer(env, SIZE)
        assert isinstance(renderer, ManiSkillMultiViewRenderer)
        pose = renderer.default_pose()
        np.testing.assert_allclose(pose, obs["extrinsics"][0].numpy(), atol=1e-5)
        rgb, depth = renderer.render(pose[None])
        assert np.array_equal(rgb[0], obs["pixels"][0].numpy())
        assert np.abs(depth[0] - obs["depth"][0].numpy()).max() <= 1e-3 + 1e-6
        np.testing.assert_allclose(renderer.intrinsics, obs["intrinsics"][0].numpy())
        np.testing.assert_allclose(td["intrinsics"][0, 0].numpy(), obs["intrinsics"][0].numpy())
        np.testing.assert_allclose(obs["extrinsics"][1].numpy(), stored_pose, atol=1e-5)
        assert torch.equal(obs["pixels"][1], td["rgb"][0, 1].clone())
        assert (obs["depth"][1] - td["depth"][0, 1]).abs().max() <= 1e-3 + 1e-6
        assert torch.equal(obs["agent_pos"], td["agent_pos"][0, 1].clone())
    finally:
        env.close()

    again = build_multiview_dataset(TASK, demos=demos, cache_dir=tmp_path, **ARGS)
    assert again.path == ds.path and again.metadata["created"] == ds.metadata["created"]
    assert ds.metadata["generation"]["views_per_s"] > 0
    print(f"\n[maniskill multiview] {time.perf_counter() - start:.1f} s in all; generation "
          f"{ds.metadata['generation']['seconds']:.2f} s for {s} x {v} views")
