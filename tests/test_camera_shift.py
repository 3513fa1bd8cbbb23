"""Orbiting a camera moves the image and the extrinsics exactly, and leaves world-frame points of static things put."""

import numpy as np
import pytest
import torch

from common.camera_geometry import backproject_depth
from envs import CameraSpec, make_env

torch.set_num_threads(1)


def _rz(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_orbit_30_degrees():
    env = make_env("adroit/door", image_size=(96, 96), observations=("pixels", "depth", "intrinsics", "extrinsics"), seed=0)
    base = env.base_env
    td0 = env.reset()
    seed = base.sim.episode_seed
    base.set_camera_shift(azimuth_deg=30.0)
    assert base.cameras[0].azimuth_deg == 0.0  # applied from the next reset only
    base.set_next_episode_seed(seed)
    td1 = env.reset()
    assert base.cameras[0].azimuth_deg == 30.0
    e0, e1 = td0["extrinsics"].double().numpy(), td1["extrinsics"].double().numpy()
    c = env.task.workspace_center
    np.testing.assert_allclose(e1[:3, :3], _rz(30) @ e0[:3, :3], atol=1e-5)
    np.testing.assert_allclose(e1[:3, 3], c + _rz(30) @ (e0[:3, 3] - c), atol=1e-5)
    assert (td0["pixels"].float() - td1["pixels"].float()).abs().mean() > 10
    # Static world: the same scene seen from both views gives the same surfaces (compare overlapping parts).
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in env.task.workspace_box)

    def cloud(td):
        p = backproject_depth(td["depth"].double(), td["intrinsics"].double(), td["extrinsics"].double())
        p = p[td["depth"] > 0]
        return p[((p >= lo) & (p <= hi)).all(-1)]

    p0, p1 = cloud(td0), cloud(td1)
    nn = torch.cdist(p1, p0).min(dim=1).values
    assert nn.median() < 0.005 and (nn < 0.02).float().mean() > 0.8
    env.close()


def test_view_shift_errors():
    env = make_env("adroit/door", image_size=(32, 32), observations=("depth", "extrinsics"), seed=0)
    with pytest.raises(ValueError, match="elevation"):
        env.base_env.set_camera_shift(elevation_deg=100.0)  # past the pole
    with pytest.raises(ValueError, match="distance_scale"):
        env.base_env.set_camera_shift(distance_scale=-0.5)
    with pytest.raises(IndexError):
        env.base_env.set_camera_shift(azimuth_deg=10.0, camera_index=3)
    env.set_camera_shift(elevation_deg=10.0, distance_scale=1.2)  # reachable through the TransformedEnv too
    e_before = env.reset()["extrinsics"]
    assert env.base_env.cameras[0].elevation_deg == 10.0
    env.close()
    with pytest.raises(ValueError, match="fovy"):
        CameraSpec("fixed", fovy=190.0)
    with pytest.raises(ValueError, match="4x4"):
        CameraSpec(None, pose=np.eye(3))
    assert e_before.shape == (4, 4)


def test_free_camera_and_multi_view_shift():
    pose = make_env("metaworld/reach-v3", observations=("extrinsics",), seed=0).reset()["extrinsics"].numpy()
    env = make_env(
        "metaworld/reach-v3",
        cameras=[CameraSpec(None, pose=pose, fovy=60.0), CameraSpec("corner2", azimuth_deg=-20.0)],
        image_size=(32, 32),
        num_points=64,
        seed=0,
    )
    td = env.reset()
    np.testing.assert_allclose(td["extrinsics"][0].numpy(), pose, atol=1e-6)
    env.set_camera_shift(azimuth_deg=15.0, camera_index=0)
    td2 = env.reset()
    assert not torch.allclose(td2["extrinsics"][0], td["extrinsics"][0])
    torch.testing.assert_close(td2["extrinsics"][1], td["extrinsics"][1])
    assert td2["point_cloud"].shape == (64, 6)
    env.close()
