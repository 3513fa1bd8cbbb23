"""Rendered depth + matrices are metrically exact: back-projection hits analytic surfaces and mj_ray, projection
lands on the right pixels (segmentation), transparent geoms get depth."""

import mujoco
import numpy as np
import pytest
import torch

from common.camera_geometry import (
    backproject_depth,
    intrinsics_from_fovy,
    invert_pose,
    look_at,
    project_points,
)
from envs import get_sim, make_env
from envs.mujoco_renderer import MujocoRGBDRenderer

torch.set_num_threads(1)
HW = (64, 80)


def _scene(name, seed=0):
    env = make_env(name, image_size=HW, observations=("depth", "intrinsics", "extrinsics"), seed=seed)
    td = env.reset()
    return env, td


def _world_points(td):
    return backproject_depth(td["depth"].double(), td["intrinsics"].double(), td["extrinsics"].double())


def _segmentation(env, td):
    base = env.base_env
    pose = td["extrinsics"].numpy()
    return base.renderer.segmentation(base.sim.data, base._cam_ids[0], pose, base._fovy(base._cameras[0], base._cam_ids[0]))


def test_pure_math():
    k = intrinsics_from_fovy(45.0, 64, 80)
    assert k[0, 0] == pytest.approx(32 / np.tan(np.radians(22.5))) and k[0, 2] == 40 and k[1, 2] == 32
    pose = torch.from_numpy(look_at([1.0, -1.0, 1.0], [0.0, 0.0, 0.0])).double()
    torch.testing.assert_close(invert_pose(pose) @ pose, torch.eye(4, dtype=torch.double))
    depth = torch.rand(2, 64, 80, dtype=torch.double) + 0.5
    kk = torch.from_numpy(k).double().expand(2, 3, 3)
    poses = pose.expand(2, 4, 4)
    pts = backproject_depth(depth, kk, poses).reshape(2, -1, 3)
    uv, z = project_points(pts, kk, poses)
    torch.testing.assert_close(z, depth.reshape(2, -1))
    v, u = torch.meshgrid(torch.arange(64.0), torch.arange(80.0), indexing="ij")
    torch.testing.assert_close(uv[0], torch.stack([u + 0.5, v + 0.5], -1).reshape(-1, 2).double(), atol=1e-4, rtol=0)


def test_table_plane_and_mj_ray():
    env, td = _scene("adroit/door")
    sim = get_sim(env)
    m, d = sim.model, sim.data
    seg = _segmentation(env, td)
    table_top = next(i for i in range(m.ngeom) if m.body(m.geom_bodyid[i]).name == "table" and m.geom_type[i] == 6)
    on_table = (seg[..., 0] == table_top) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    pts = _world_points(td)
    assert on_table.sum() > 100
    top_z = d.geom_xpos[table_top, 2] + m.geom_size[table_top, 2]
    assert np.abs(pts[torch.from_numpy(on_table)][:, 2].numpy() - top_z).max() < 1e-3  # 1 mm
    # Ray casting along pixel rays from the camera centre agrees with back-projection.
    pose = td["extrinsics"].double().numpy()
    k_inv = np.linalg.inv(td["intrinsics"].double().numpy())
    groups = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)
    rng = np.random.default_rng(0)
    valid = np.argwhere(td["depth"].numpy() > 0)
    checked = 0
    for i, j in valid[rng.choice(len(valid), 60, replace=False)]:
        ray = pose[:3, :3] @ (k_inv @ np.array([j + 0.5, i + 0.5, 1.0]))
        geom = np.zeros(1, dtype=np.int32)
        dist = mujoco.mj_ray(m, d, pose[:3, 3], ray, groups, 1, -1, geom)  # ray has unit camera-z: dist = depth
        if dist < 0:
            continue
        hit = pose[:3, 3] + dist * ray
        if np.linalg.norm(hit - pts[i, j].numpy()) < 1e-3:
            checked += 1
    assert checked >= 50, f"only {checked}/60 pixels agree with mj_ray to 1 mm"  # a few fall on geom edges
    env.close()


def test_sphere_surface():
    env, td = _scene("adroit/relocate")
    sim = get_sim(env)
    m, d = sim.model, sim.data
    ball = m.geom("sphere").id
    seg = _segmentation(env, td)
    on_ball = torch.from_numpy((seg[..., 0] == ball) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)))
    assert on_ball.sum() >= 5
    radius = np.linalg.norm(_world_points(td)[on_ball].numpy() - d.geom_xpos[ball], axis=-1)
    assert np.abs(radius - m.geom_size[ball, 0]).max() < 1e-3
    env.close()


def test_projection_lands_on_body_pixels():
    # Centres of the door handle's visible geoms, seen from the default camera (nothing occludes them at reset).
    env, td = _scene("adroit/door")
    sim = get_sim(env)
    m, d = sim.model, sim.data
    seg = _segmentation(env, td)
    latch = m.body("latch").id
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == latch and m.geom_group[g] <= 2]
    uv, z = project_points(torch.from_numpy(d.geom_xpos[geoms]).float(), td["intrinsics"], td["extrinsics"])
    hits = 0
    for (u, v), depth in zip(uv.tolist(), z.tolist()):
        assert depth > 0 and 0 <= u < HW[1] and 0 <= v < HW[0]
        g, kind = seg[int(v), int(u)]
        hits += int(kind == int(mujoco.mjtObj.mjOBJ_GEOM) and m.geom_bodyid[g] == latch)
    assert hits >= max(1, len(geoms) // 2), f"{hits}/{len(geoms)} handle geoms project onto handle pixels"
    env.close()


def test_pose_override_matches_named_camera():
    env, td = _scene("metaworld/button-press-v3")
    base = env.base_env
    r = base.renderer
    cam = base._cam_ids[0]
    rgb_named, depth_named = r.render(base.sim.data, cam)
    pose = r.camera_pose(base.sim.data, cam)
    rgb_pose, depth_pose = r.render(base.sim.data, None, pose, float(base.sim.model.cam_fovy[cam]))
    assert np.abs(depth_named - depth_pose).max() < 1e-4  # free camera with the same pose: same geometry
    cam_rgb, cam_depth = r.render(base.sim.data, cam, pose)  # overriding a named camera with its own pose
    assert np.abs(rgb_named.astype(int) - cam_rgb).max() <= 1 and np.abs(depth_named - cam_depth).max() < 1e-4
    env.close()


def test_transparent_pen_has_depth():
    env, td = _scene("adroit/pen")
    sim = get_sim(env)
    m = sim.model
    seg = _segmentation(env, td)
    pts = _world_points(td)
    for name in ("pen", "target"):
        gid = m.geom(name).id
        assert 0 < m.geom_rgba[gid, 3] < 1
        mask = (seg[..., 0] == gid) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
        assert mask.sum() >= 5
        # the points must lie on the (transparent) object, far above the table at z = 0
        centre = sim.data.geom_xpos[gid]
        size = np.linalg.norm(m.geom_size[gid]) + 1e-3
        dist = np.linalg.norm(pts[torch.from_numpy(mask)].numpy() - centre, axis=-1)
        assert np.quantile(dist, 0.9) < size, f"{name}: depth went through the transparent geom"
    env.close()


def test_renderer_rejects_bad_sizes():
    env, _ = _scene("adroit/door")
    with pytest.raises(ValueError):
        MujocoRGBDRenderer(get_sim(env).model, 0, 10)
    env.close()
