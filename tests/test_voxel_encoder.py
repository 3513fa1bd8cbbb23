"""DP4 global voxel encoder: axis order of the grid, trilinear sampling at voxel centres, shapes and gradients."""

import pytest
import torch

from encoders.voxel_encoder import VoxelEncoder, sample_volume

torch.set_num_threads(1)

BOX_MIN, BOX_MAX = (-0.5, -0.4, 0.0), (0.5, 0.4, 0.6)


def test_point_lands_in_the_right_voxel_axis_order():
    enc = VoxelEncoder(BOX_MIN, BOX_MAX, resolution=(10, 8, 6))  # nx, ny, nz -> voxel 0.1 m on every axis
    # Voxel (ix=7, iy=2, iz=4): centre = min + (i + .5) * 0.1.
    point = torch.tensor([[[-0.5 + 0.75, -0.4 + 0.25, 0.45, 0.9, 0.2, 0.1]]])
    grid = enc.voxelize(point)
    assert grid.shape == (1, 7, 6, 8, 10)  # [B, C, D=z, H=y, W=x]
    occupied = torch.nonzero(grid[0, 0])
    assert occupied.tolist() == [[4, 2, 7]]  # (z, y, x)
    assert torch.allclose(grid[0, 1:4, 4, 2, 7], torch.tensor([0.9, 0.2, 0.1]))
    # Coordinate channels hold the normalised (x, y, z) of each voxel centre.
    assert torch.allclose(grid[0, 4:7, 4, 2, 7], torch.tensor([0.5, -0.375, 0.5]), atol=1e-6)


def test_points_outside_box_are_dropped_and_colours_averaged():
    enc = VoxelEncoder(BOX_MIN, BOX_MAX, resolution=4)
    pts = torch.tensor([[[0.0, 0.0, 0.1, 1.0, 0.0, 0.0], [0.01, 0.01, 0.11, 0.0, 1.0, 0.0],
                         [2.0, 0.0, 0.1, 1.0, 1.0, 1.0]]])
    grid = enc.voxelize(pts)
    assert grid[0, 0].sum() == 1
    z, y, x = torch.nonzero(grid[0, 0])[0].tolist()
    assert torch.allclose(grid[0, 1:4, z, y, x], torch.tensor([0.5, 0.5, 0.0]))


def test_trilinear_sampling_at_voxel_centres_returns_voxel_features():
    nx, ny, nz = 5, 4, 3
    box_min, box_max = torch.tensor(BOX_MIN), torch.tensor(BOX_MAX)
    volume = torch.randn(2, 7, nz, ny, nx)
    ix, iy, iz = torch.meshgrid(torch.arange(nx), torch.arange(ny), torch.arange(nz), indexing="ij")
    idx = torch.stack((ix, iy, iz), -1).reshape(-1, 3)
    size = (box_max - box_min) / torch.tensor([nx, ny, nz])
    centres = box_min + (idx + 0.5) * size
    feats = sample_volume(volume, centres.expand(2, -1, -1), box_min, box_max)
    expected = volume[:, :, idx[:, 2], idx[:, 1], idx[:, 0]].transpose(1, 2)
    assert torch.allclose(feats, expected, atol=1e-5)
    # Halfway between two x-neighbours: the mean of the two voxels.
    mid = (centres[0] + centres[nz * ny]) / 2  # idx rows 0 and nz*ny differ by one in x
    got = sample_volume(volume, mid.reshape(1, 1, 3).expand(2, 1, 3), box_min, box_max)[:, 0]
    assert torch.allclose(got, (volume[:, :, 0, 0, 0] + volume[:, :, 0, 0, 1]) / 2, atol=1e-5)


def test_encoder_shapes_and_gradients():
    enc = VoxelEncoder(BOX_MIN, BOX_MAX, resolution=12, width=8, feature_dim=16, out_dim=32)
    pts = torch.rand(3, 2, 64, 6) * 0.4
    volume, pooled = enc(pts)
    assert volume.shape == (6, 16, 12, 12, 12)
    assert pooled.shape == (3, 2, 32)
    feats = enc.sample(volume, pts.reshape(6, 64, 6)[..., :3])
    assert feats.shape == (6, 64, 16)
    (feats.square().mean() + pooled.square().mean()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in enc.parameters())


def test_bad_arguments():
    with pytest.raises(ValueError, match="min < max"):
        VoxelEncoder((0, 0, 0), (1, 0, 1))
    enc = VoxelEncoder(BOX_MIN, BOX_MAX, resolution=4)
    with pytest.raises(ValueError, match="points must be"):
        enc(torch.rand(2, 10, 3))  # use_rgb expects 6 channels
