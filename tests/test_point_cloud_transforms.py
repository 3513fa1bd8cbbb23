"""DepthToPointCloud / CropPointCloud / FarthestPointSample / voxelize on synthetic data (exact expectations)."""

import fpsample
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from common.camera_geometry import intrinsics_from_fovy, look_at
from common.voxel import voxelize
from envs.transforms import CropPointCloud, DepthToPointCloud, FarthestPointSample, farthest_point_sample
from envs.transforms.fps import fps_indices_torch

torch.set_num_threads(1)


def _coverage(points, sampled):
    """Largest distance from any point to its nearest sample (smaller = better FPS)."""
    return torch.cdist(points, sampled).min(dim=1).values.max().item()


def test_depth_to_cloud_and_crop_batched_views():
    h, w = 8, 10
    k = torch.from_numpy(intrinsics_from_fovy(60.0, h, w))
    down = torch.from_numpy(look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0)))  # looks at the z=0 plane
    depth = torch.full((3, 2, h, w), 2.0)
    depth[:, 1, :, : w // 2] = 0.0  # invalid half of view 1
    td = TensorDict(
        depth=depth,
        intrinsics=k.expand(3, 2, 3, 3),
        extrinsics=down.expand(3, 2, 4, 4),
        pixels=torch.full((3, 2, h, w, 3), 255, dtype=torch.uint8),
        batch_size=[3],
    )
    td = DepthToPointCloud()(td)
    assert td["point_cloud"].shape == (3, 2 * h * w, 6) and td["point_cloud_mask"].shape == (3, 2 * h * w)
    assert td["point_cloud_mask"].sum(-1).tolist() == [2 * h * w - h * w // 2] * 3
    valid = td["point_cloud"][td["point_cloud_mask"]]
    assert valid[:, 2].abs().max() < 1e-5 and torch.allclose(valid[:, 3:], torch.ones_like(valid[:, 3:]))
    td = CropPointCloud((0.0, -5.0, -0.1), (5.0, 5.0, 0.1))(td)
    kept = td["point_cloud"][td["point_cloud_mask"]]
    assert (kept[:, 0] >= 0).all() and td["point_cloud_mask"].sum() < 3 * (2 * h * w - h * w // 2)
    with pytest.raises(ValueError):
        CropPointCloud((0, 0, 0), (1, -1, 1))


def test_fps_quality_matches_fpsample_and_torch_matches_exact():
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3000, 3, generator=g)
    exact = torch.from_numpy(fpsample.fps_sampling(pts.numpy(), 256, start_idx=0).astype(np.int64))
    ours_bucket = farthest_point_sample(pts, 256, backend="fpsample")
    ours_torch = farthest_point_sample(pts, 256, backend="torch")
    ref = _coverage(pts, pts[exact])
    assert _coverage(pts, ours_bucket) < 1.25 * ref
    assert _coverage(pts, ours_torch) == pytest.approx(ref, rel=1e-3)
    idx = fps_indices_torch(pts[None], None, 256)[0]
    assert len(set(idx.tolist()) & set(exact.tolist())) >= 250  # same algorithm, same start (ties aside)


def test_fps_mask_padding_and_empty():
    pts = torch.randn(2, 100, 6)
    mask = torch.zeros(2, 100, dtype=torch.bool)
    mask[0, 10:60] = True  # 50 valid < 64 requested -> every valid point once, then cycled again
    for backend in ("fpsample", "torch", "fpsample_exact"):
        out = farthest_point_sample(pts, 64, mask, backend=backend)
        assert out.shape == (2, 64, 6)
        torch.testing.assert_close(out[0, :50], pts[0, 10:60])
        torch.testing.assert_close(out[0, 50:], pts[0, 10:24])
        assert (out[1] == 0).all()  # no valid point at all
    mask[0] = True
    mask[0, :5] = False
    for backend in ("fpsample", "torch"):
        out = farthest_point_sample(pts, 32, mask, backend=backend)
        assert not any(torch.equal(o, p) for o in out[0] for p in pts[0, :5])  # invalid points never chosen
    with pytest.raises(ValueError):
        farthest_point_sample(pts, 8, backend="gpu")


def test_fps_transform_spec_and_forward():
    td = TensorDict(point_cloud=torch.rand(4, 500, 3), point_cloud_mask=torch.ones(4, 500, dtype=torch.bool), batch_size=[4])
    out = FarthestPointSample(32)(td)
    assert out["point_cloud"].shape == (4, 32, 3) and "point_cloud_mask" not in out.keys()


def test_voxelize_axis_order_and_grid_sample():
    box = ((0.0, 0.0, 0.0), (1.0, 2.0, 4.0))
    points = torch.tensor([[0.05, 0.1, 0.2], [0.95, 1.9, 3.8], [0.96, 1.95, 3.85], [5.0, 0.0, 0.0]])
    colors = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    grid = voxelize(points, colors, box, (10, 20, 40))  # (nx, ny, nz)
    assert grid.shape == (4, 40, 20, 10)  # [C, D=z, H=y, W=x]
    assert grid[0].sum() == 2  # the out-of-box point is dropped, two points share the far corner voxel
    assert grid[0, 2, 1, 0] == 1 and torch.allclose(grid[1:, 2, 1, 0], torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(grid[1:, 38, 19, 9], torch.tensor([0.0, 0.5, 0.5]))
    # grid_sample with (x, y, z) normalised coordinates reads the voxel of that point
    lo, hi = torch.tensor(box[0]), torch.tensor(box[1])
    q = (points[:1] - lo) / (hi - lo) * 2 - 1
    sampled = F.grid_sample(grid[None], q.view(1, 1, 1, 1, 3), mode="nearest", align_corners=False)
    torch.testing.assert_close(sampled.flatten(), torch.tensor([1.0, 1.0, 0.0, 0.0]))
    batched = voxelize(points.expand(2, 4, 3), None, box, 8)
    assert batched.shape == (2, 1, 8, 8, 8)


@pytest.mark.parametrize("backend", ["fpsample", "torch"])
def test_fused_point_cloud_matches_chain_on_synthetic_views(backend):
    from common.camera_geometry import transform_points
    from envs.transforms import FusedPointCloud
    from envs.transforms.fused import rigid_transform

    g = torch.Generator().manual_seed(1)
    h, w = 12, 16
    k = torch.from_numpy(intrinsics_from_fovy(50.0, h, w)).expand(2, 3, 3)
    poses = torch.stack([torch.from_numpy(look_at([1.5, 0.3, 1.0], [0, 0, 0])), torch.from_numpy(look_at([-1.0, 1.0, 1.2], [0, 0, 0.1]))])
    depth = 1.0 + torch.rand(2, h, w, generator=g)
    depth[depth > 1.8] = 0.0  # some invalid pixels
    pixels = torch.randint(0, 256, (2, h, w, 3), dtype=torch.uint8, generator=g)
    box = ((-0.4, -0.4, -0.3), (0.4, 0.4, 0.3))
    td = TensorDict(depth=depth, intrinsics=k, extrinsics=poses, pixels=pixels, batch_size=[])
    for tr in (DepthToPointCloud(), CropPointCloud(*box)):
        td = tr(td)
    for num in (16, 10_000):  # FPS and the "fewer valid points than N" padding
        fused = FusedPointCloud(num, *box, backend=backend)
        out = fused(depth, k, poses, pixels)
        ref = farthest_point_sample(td["point_cloud"], num, td["point_cloud_mask"], backend=backend)
        assert out.shape == (num, 6) and torch.equal(out, ref)
    assert torch.equal(fused(depth, k, poses, pixels), out)  # cached rays give the same result
    empty = FusedPointCloud(8, (5, 5, 5), (6, 6, 6), rgb=False)(depth, k, poses)
    assert empty.shape == (8, 3) and (empty == 0).all()
    pts = torch.randn(500, 3, generator=g)
    assert torch.equal(rigid_transform(pts, poses[0]), transform_points(pts, poses[0]))
    with pytest.raises(ValueError):
        FusedPointCloud(8, (0, 0, 0), (1, -1, 1))
    with pytest.raises(ValueError):
        FusedPointCloud(8, (0, 0, 0), (1, 1, 1))(depth, k, poses)  # rgb=True needs pixels
