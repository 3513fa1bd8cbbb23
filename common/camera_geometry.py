"""Camera geometry in rl4d's one convention (see docs/CONVENTIONS.md).

* Intrinsics ``K`` are pixel-unit 3x3 matrices; pixel ``(row i, col j)`` has its centre at ``(u, v) = (j + .5, i + .5)``.
* Extrinsics are camera-to-world 4x4 matrices in the OpenCV camera frame (x right, y down, z forward).
* Depth is metric z-depth along +z of the camera; ``0`` marks invalid pixels.

Every function is batched over arbitrary leading dimensions and works on CPU or CUDA tensors.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# MuJoCo cameras look down -z with y up (OpenGL); OpenCV looks down +z with y down.
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole intrinsics (3x3, float32) for a vertical field of view in degrees, square pixels."""
    if not 0.0 < fovy_deg < 180.0:
        raise ValueError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
    f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float32)


def mujoco_camera_to_world(cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV frame) from MuJoCo's ``data.cam_xpos[i]`` and ``data.cam_xmat[i]``.

    ``cam_xmat`` holds the camera axes as columns (x right, y up, z backwards); flipping y and z gives OpenCV's.
    """
    pose = np.eye(4)
    pose[:3, :3] = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3) @ MUJOCO_TO_OPENCV
    pose[:3, 3] = np.asarray(cam_xpos, dtype=np.float64)
    return pose.astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world 4x4 (OpenCV frame) of a camera at ``eye`` looking at ``target`` with ``up`` roughly up."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z = forward / norm
    x = np.cross(z, up)  # OpenCV: x right = forward x up ... (z cross -y) -> right-handed with y down
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose.astype(np.float32)


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres ``[H, W, 3]`` with ``(u, v, 1) = (j + .5, i + .5, 1)``."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=-1)


def camera_rays(intrinsics: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Per-pixel camera-frame rays with unit z (``K^-1 [u, v, 1]``): ``[..., H, W, 3]`` for ``K`` of ``[..., 3, 3]``."""
    grid = pixel_grid(height, width, device=intrinsics.device, dtype=intrinsics.dtype)
    k_inv = torch.linalg.inv(intrinsics)
    return torch.einsum("...ij,hwj->...hwi", k_inv, grid)


def backproject_depth(
    depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor | None = None
) -> torch.Tensor:
    """Lift a depth map to 3D points.

    Args:
        depth: ``[..., H, W]`` metric z-depth.
        intrinsics: ``[..., 3, 3]``.
        extrinsics: ``[..., 4, 4]`` camera-to-world; ``None`` keeps points in the camera frame.
    Returns:
        ``[..., H, W, 3]`` points (world frame if ``extrinsics`` is given). Invalid pixels (depth 0) map to the
        camera centre; mask them with ``depth > 0``.
    """
    height, width = depth.shape[-2:]
    points = camera_rays(intrinsics, height, width) * depth.unsqueeze(-1)
    if extrinsics is None:
        return points
    return transform_points(points, extrinsics)


def transform_points(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Apply a 4x4 rigid transform ``[..., 4, 4]`` to points ``[..., *P, 3]`` (P any number of point dims)."""
    rot = pose[..., :3, :3]
    trans = pose[..., :3, 3]
    extra = (points.dim() - 1) - (rot.dim() - 2)  # point dims between the batch dims and xyz
    for _ in range(extra):
        rot = rot.unsqueeze(-3)
        trans = trans.unsqueeze(-2)
    return (rot @ points.unsqueeze(-1)).squeeze(-1) + trans


def invert_pose(pose: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid 4x4 transforms ``[..., 4, 4]`` (exact for rotations, cheaper than ``linalg.inv``)."""
    rot_t = pose[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(pose)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ pose[..., :3, 3:4]).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


def project_points(
    points_world: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points ``[..., P, 3]`` into a camera.

    Returns ``(uv, z)``: continuous pixel coordinates ``[..., P, 2]`` (pixel ``(i, j)`` covers
    ``u in [j, j+1)``, ``v in [i, i+1)``) and camera z-depth ``[..., P]`` (points behind the camera have ``z <= 0``).
    """
    cam = transform_points(points_world, invert_pose(extrinsics))
    z = cam[..., 2]
    proj = (intrinsics.unsqueeze(-3) @ cam.unsqueeze(-1)).squeeze(-1)
    uv = proj[..., :2] / z.clamp_min(1e-9).unsqueeze(-1)
    return uv, z


def orbit_pose(
    pose: np.ndarray,
    center: np.ndarray,
    azimuth_deg: float = 0.0,
    elevation_deg: float = 0.0,
    distance_scale: float = 1.0,
) -> np.ndarray:
    """Move a camera on a sphere around ``center`` while it keeps looking the same way relative to the centre.

    * ``azimuth_deg`` rotates the whole camera rigidly about the vertical (world z) axis through ``center``
      (the DiffuView view-shift protocol);
    * ``elevation_deg`` then tilts it about the horizontal axis through ``center`` that is perpendicular to the
      camera's horizontal viewing direction (positive = higher);
    * ``distance_scale`` scales the camera's distance to ``center``.
    Returns a new camera-to-world 4x4. Raises ``ValueError`` for a pose that cannot be honoured (the camera would
    pass over the vertical axis or collapse onto the centre).
    """
    if distance_scale <= 0:
        raise ValueError(f"distance_scale must be positive, got {distance_scale}")
    pose = np.asarray(pose, dtype=np.float64)
    center = np.asarray(center, dtype=np.float64)
    out = pose.copy()
    offset = pose[:3, 3] - center
    if abs(elevation_deg) > 0:
        horizontal = np.array([offset[0], offset[1], 0.0])
        if np.linalg.norm(horizontal) < 1e-6:
            raise ValueError("cannot change elevation of a camera directly above the orbit centre")
        current = math.degrees(math.atan2(offset[2], np.linalg.norm(horizontal)))
        new = current + elevation_deg
        if not -89.0 < new < 89.0:
            raise ValueError(
                f"elevation change of {elevation_deg} deg moves the camera to {new:.1f} deg; must stay in (-89, 89)"
            )
        axis = np.cross(horizontal / np.linalg.norm(horizontal), [0.0, 0.0, 1.0])
        rot = _axis_angle(axis, math.radians(elevation_deg))
        offset = rot @ offset
        out[:3, :3] = rot @ out[:3, :3]
    rot_z = _axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(azimuth_deg))
    out[:3, :3] = rot_z @ out[:3, :3]
    out[:3, 3] = center + distance_scale * (rot_z @ offset)
    return out.astype(np.float32)


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (Rodrigues) for a unit ``axis`` and ``angle`` in radians."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
