"""Point-cloud processing as TorchRL transforms: depth -> cloud -> crop -> FPS, and a voxel-grid helper."""

from envs.transforms.fused import FusedPointCloud
from envs.transforms.fps import FarthestPointSample, farthest_point_sample, fps_indices_torch
from envs.transforms.point_cloud import CropPointCloud, DepthToPointCloud
from envs.transforms.voxel import voxelize

__all__ = [
    "CropPointCloud",
    "DepthToPointCloud",
    "FarthestPointSample",
    "FusedPointCloud",
    "farthest_point_sample",
    "fps_indices_torch",
    "voxelize",
]
