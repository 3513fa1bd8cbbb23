"""TorchRL transforms: point-cloud processing (depth -> cloud -> crop -> FPS) and ending episodes at success."""

from envs.transforms.fps import FarthestPointSample, farthest_point_sample, fps_indices_torch
from envs.transforms.fused import FusedPointCloud
from envs.transforms.point_cloud import CropPointCloud, DepthToPointCloud
from envs.transforms.terminate_on_success import TerminateOnSuccess

__all__ = [
    "CropPointCloud",
    "DepthToPointCloud",
    "FarthestPointSample",
    "FusedPointCloud",
    "TerminateOnSuccess",
    "farthest_point_sample",
    "fps_indices_torch",
]
