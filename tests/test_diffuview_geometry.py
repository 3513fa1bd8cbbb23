"""DiffuView geometry: Plücker ray maps, intrinsics rescaling and z-buffered depth warping."""

import numpy as np
import pytest
import torch

from common.camera_geometry import intrinsics_from_fovy, look_at
from encoders.diffuview.geometry import (
    plucker_rays,
    project_depth_to_camera,
    relative_poses,
    scale_intrinsics,
    warp_rgbd,
    warp_sources,
)

torch.set_num_threads(1)
H, W = 24, 32


def _k(h=H, w=W, fovy=60.0):
    return torch.from_numpy(intrinsics_from_fovy(fovy, h, w))


def _random_pose(gen):
    q = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))[0]
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = q
    pose[:3, 3] = torch.randn(3, generator=gen, dtype=torch.float64)
    return pose.float()


def test_plucker_unit_direction_orthogonal_moment_and_known_centre_ray():
    even_k = _k(25, 33)  # odd size: the centre pixel's centre is the principal point
    rays = plucker_rays(even_k, torch.eye(4), 25, 33)
    assert rays.shape == (6, 25, 33)
    d, m = rays[:3], rays[3:]
    torch.testing.assert_close(d.norm(dim=0), torch.ones(25, 33))
    torch.testing.assert_close((d * m).sum(0), torch.zeros(25, 33), atol=1e-6, rtol=0)
    torch.testing.assert_close(d[:, 12, 16], torch.tensor([0.0, 0.0, 1.0]))
    torch.testing.assert_close(m, torch.zeros_like(m))  # origin at 0: no moment
    # a camera translated by t: moment = t x d, and d . m = 0 everywhere
    pose = torch.eye(4)
    pose[:3, 3] = torch.tensor([0.3, -0.2, 0.5])
    rays = plucker_rays(_k(), pose, H, W)
    d, m = rays[:3], rays[3:]
    expected = torch.linalg.cross(pose[:3, 3].view(3, 1, 1).expand_as(d), d, dim=0)
    torch.testing.assert_close(m, expected)
    torch.testing.assert_close((d * m).sum(0), torch.zeros(H, W), atol=1e-6, rtol=0)


def test_plucker_moment_invariant_when_origin_slides_along_ray():
    gen = torch.Generator().manual_seed(0)
    pose = _random_pose(gen)
    rays = plucker_rays(_k(), pose, H, W)
    d = rays[:3]
    # sliding the camera along the optical axis moves the origin along the centre ray only; test per pixel instead:
    origin = pose[:3, 3].view(3, 1, 1)
    slid = origin + 0.7 * d  # a point further along each pixel's ray
    m_slid = torch.linalg.cross(slid.expand_as(d), d, dim=0)
    torch.testing.assert_close(m_slid, rays[3:], atol=1e-5, rtol=0)


def test_plucker_relative_pose_invariance():
    gen = torch.Generator().manual_seed(1)
    poses = torch.stack([_random_pose(gen) for _ in range(3)])
    ks = _k().expand(3, 3, 3)
    ref = poses[0]
    base = plucker_rays(ks, poses, H, W, reference=ref)
    g = _random_pose(gen)
    moved = plucker_rays(ks, g @ poses, H, W, reference=g @ ref)
    torch.testing.assert_close(base, moved, atol=1e-4, rtol=1e-4)
    # the reference camera itself is the identity
    torch.testing.assert_close(base[0], plucker_rays(_k(), torch.eye(4), H, W), atol=1e-5, rtol=0)
    torch.testing.assert_close(relative_poses(poses, ref)[0], torch.eye(4), atol=1e-5, rtol=0)


def test_scale_intrinsics_maps_pixel_edges():
    k = _k(48, 64)
    k2 = scale_intrinsics(k, (48, 64), (24, 16))
    torch.testing.assert_close(k2[0], torch.tensor([k[0, 0] * 0.25, 0.0, 8.0]))
    torch.testing.assert_close(k2[1], torch.tensor([0.0, k[1, 1] * 0.5, 12.0]))
    # the same 3D point lands on proportionally the same continuous pixel coordinate
    x = torch.tensor([0.1, -0.05, 1.0])
    uv1 = (k @ x)[:2] / x[2]
    uv2 = (k2 @ x)[:2] / x[2]
    torch.testing.assert_close(uv2, uv1 * torch.tensor([16 / 64, 24 / 48]))
    with pytest.raises(ValueError):
        scale_intrinsics(k, (0, 64), (24, 16))


def _scene(h=H, w=W):
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    rgb = torch.stack([u / w, v / h, 0.5 * torch.ones_like(u)])
    return rgb


def test_warp_into_own_camera_is_identity_on_valid_pixels():
    gen = torch.Generator().manual_seed(2)
    pose = _random_pose(gen)
    rgb = torch.rand(3, H, W, generator=gen)
    depth = 0.5 + torch.rand(H, W, generator=gen)
    depth[0, :5] = 0.0  # invalid pixels become holes
    out, d_out, mask = warp_rgbd(rgb, depth, _k(), pose, _k(), pose)
    assert mask.sum() == (depth > 0).sum()
    assert not mask[0, :5].any()
    torch.testing.assert_close(out[:, mask], rgb[:, mask], atol=1e-5, rtol=0)
    torch.testing.assert_close(d_out[mask], depth[mask], atol=1e-4, rtol=0)


def test_warp_of_plane_follows_homography():
    # source at the world origin, fronto-parallel plane z = dist: n = (0, 0, 1), n^T X_s = dist
    dist = 2.0
    k_s, k_t = _k(), _k(fovy=50.0)
    src = torch.eye(4)
    tgt = torch.from_numpy(look_at(np.array([0.25, -0.1, 0.1]), np.array([0.05, 0.0, dist]), up=(0, -1, 0)))
    depth = torch.full((H, W), dist)
    uv, z = project_depth_to_camera(depth, k_s, src, k_t, tgt)
    # target-from-source transform X_t = R X_s + t; for n^T X_s = dist: X_t = (R + t n^T / dist) X_s
    # (the plane homography K_t (R - t n^T / d) K_s^-1 is the same matrix for the plane n^T X + d = 0)
    w2t = torch.linalg.inv(tgt)
    rot, t = w2t[:3, :3], w2t[:3, 3:]
    n = torch.tensor([[0.0, 0.0, 1.0]])
    hom = k_t @ (rot + t @ n / dist) @ torch.linalg.inv(k_s)
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    p = torch.stack([u, v, torch.ones_like(u)], -1) @ hom.T
    torch.testing.assert_close(uv, p[..., :2] / p[..., 2:], atol=1e-3, rtol=1e-4)
    # and the warped image: each valid target pixel shows the colour of its homography pre-image (within a pixel)
    rgb = _scene()
    out, d_out, mask = warp_rgbd(rgb, depth, k_s, src, k_t, tgt)
    assert mask.float().mean() > 0.3
    q = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(hom).T
    pre = q[..., :2] / q[..., 2:]
    expected = torch.stack([pre[..., 0] / W, pre[..., 1] / H])
    err = (out[:2] - expected).abs()[:, mask]
    assert err.max() < 1.5 / H
    assert z.min() - 1e-4 <= d_out[mask].min() and d_out[mask].max() <= z.max() + 1e-4
    assert (d_out[~mask] == 0).all()


def test_warp_sources_zbuffer_keeps_nearest_surface():
    k = _k()
    src = torch.eye(4).expand(2, 4, 4)
    near = torch.full((H, W), 1.0)
    far = torch.full((H, W), 3.0)
    rgb = torch.stack([torch.ones(3, H, W), torch.zeros(3, H, W)])  # far source white, near source black
    out, d_out, mask = warp_sources(
        rgb[None],
        torch.stack([far, near])[None],
        k.expand(1, 2, 3, 3),
        src[None],
        k.expand(1, 1, 3, 3),
        torch.eye(4).expand(1, 1, 4, 4),
    )
    # both sources project onto the same target pixels; order of sources must not matter
    assert out.shape == (1, 1, 3, H, W) and mask.all()
    torch.testing.assert_close(d_out, torch.ones_like(d_out))
    torch.testing.assert_close(out[0, 0, :, mask[0, 0]], torch.zeros(3, int(mask.sum())))
    with pytest.raises(ValueError):
        warp_rgbd(torch.rand(4, H, W), near, k, torch.eye(4), k, torch.eye(4))


def test_batched_warp_matches_per_element():
    gen = torch.Generator().manual_seed(3)
    src = torch.stack([_random_pose(gen) for _ in range(3)])
    tgt = src @ torch.stack([_random_pose(gen) * 0 + torch.eye(4) for _ in range(3)])
    tgt[:, :3, 3] += 0.05 * torch.randn(3, 3, generator=gen)
    rgb = torch.rand(3, 3, H, W, generator=gen)
    depth = 1 + torch.rand(3, H, W, generator=gen)
    k = _k().expand(3, 3, 3)
    batched = warp_rgbd(rgb, depth, k, src, k, tgt)
    for i in range(3):
        single = warp_rgbd(rgb[i], depth[i], k[i], src[i], k[i], tgt[i])
        for a, b in zip(batched, single):
            torch.testing.assert_close(a[i], b)
