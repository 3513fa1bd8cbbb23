"""Which cameras an env renders, and where: ``CameraSpec`` and the per-step pose it resolves to.

A ``CameraSpec`` names a camera of the scene XML (or ``None`` for a free camera), optionally overrides its pose and
field of view, and optionally shifts it on a sphere around an orbit centre (the DiffuView view-shift protocol, via
``camera_geometry.orbit_pose``). All poses are camera-to-world 4x4 in the OpenCV frame.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from common.camera_geometry import look_at, orbit_pose


@dataclasses.dataclass
class CameraSpec:
    """One view of a task.

    Attributes:
        name: a camera in the scene XML, or ``None`` for a free camera (then ``pose`` or the task's default free
            pose is used).
        pose: optional camera-to-world 4x4 (OpenCV) that replaces the named camera's pose.
        fovy: optional vertical field of view in degrees (default: the named camera's, else MuJoCo's global fovy).
        azimuth_deg: rotation about the world z axis through ``orbit_center`` (positive = counter-clockwise seen
            from above).
        elevation_deg: tilt up (positive) / down about the horizontal axis through ``orbit_center``.
        distance_scale: multiplies the camera's distance to ``orbit_center`` (> 0).
        orbit_center: xyz centre of the orbit; ``None`` = the task's workspace box centre.
        upright: roll the camera by 180 deg about its viewing axis when its image would be upside-down (MetaWorld's
            ``corner``, ``corner2``, ``corner4`` have their y axis pointing down in the XML). The matrices always
            describe the pose really rendered.
    """

    name: str | None = None
    pose: np.ndarray | None = None
    fovy: float | None = None
    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0
    distance_scale: float = 1.0
    orbit_center: Sequence[float] | None = None
    upright: bool = True

    def __post_init__(self) -> None:
        if self.pose is not None:
            pose = np.asarray(self.pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"CameraSpec.pose must be a 4x4 camera-to-world matrix, got shape {pose.shape}")
            rot = pose[:3, :3]
            if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
                raise ValueError("CameraSpec.pose rotation must be orthonormal and right-handed")
            self.pose = pose.astype(np.float32)
        if self.fovy is not None and not 0.0 < float(self.fovy) < 180.0:
            raise ValueError(f"CameraSpec.fovy must be in (0, 180) degrees, got {self.fovy}")
        if not self.distance_scale > 0:
            raise ValueError(f"CameraSpec.distance_scale must be positive, got {self.distance_scale}")
        for field in ("azimuth_deg", "elevation_deg", "distance_scale"):
            if not math.isfinite(float(getattr(self, field))):
                raise ValueError(f"CameraSpec.{field} must be finite, got {getattr(self, field)}")
        if self.orbit_center is not None and np.asarray(self.orbit_center).shape != (3,):
            raise ValueError(f"CameraSpec.orbit_center must be xyz, got {self.orbit_center}")

    @property
    def has_shift(self) -> bool:
        return self.azimuth_deg != 0.0 or self.elevation_deg != 0.0 or self.distance_scale != 1.0

    def label(self) -> str:
        base = self.name if self.name is not None else "free"
        if self.has_shift:
            base += f"@az{self.azimuth_deg:g},el{self.elevation_deg:g},d{self.distance_scale:g}"
        return base


def as_camera_specs(cameras, default_name: str) -> list[CameraSpec]:
    """Normalise the ``cameras`` argument of ``make_env``: None | str | CameraSpec | list of them -> list[CameraSpec]."""
    if cameras is None:
        return [CameraSpec(name=default_name)]
    if isinstance(cameras, (str, CameraSpec)):
        cameras = [cameras]
    specs = []
    for cam in cameras:
        if isinstance(cam, str):
            specs.append(CameraSpec(name=cam))
        elif isinstance(cam, CameraSpec):
            specs.append(dataclasses.replace(cam))
        else:
            raise ValueError(f"cameras must be None, a camera name, a CameraSpec or a list of them; got {cam!r}")
    if not specs:
        raise ValueError("cameras is an empty list; pass None for the task's default camera")
    return specs


def make_upright(pose: np.ndarray) -> np.ndarray:
    """Roll a camera 180 deg about its optical axis if its image 'down' direction points up in the world."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose[2, 1] > 1e-6:  # OpenCV y (image down) has a positive world-z component: upside-down
        pose = pose.copy()
        pose[:3, 0] *= -1.0
        pose[:3, 1] *= -1.0
    return pose.astype(np.float32)


def default_free_pose(center: np.ndarray, distance: float) -> np.ndarray:
    """A free camera in front of (-y) and above the centre, looking at it from 35 deg elevation."""
    center = np.asarray(center, dtype=np.float64)
    elev = math.radians(35.0)
    eye = center + distance * np.array([0.0, -math.cos(elev), math.sin(elev)])
    return look_at(eye, center)


def resolve_pose(spec: CameraSpec, base_pose: np.ndarray, default_center: np.ndarray) -> np.ndarray:
    """Final camera-to-world pose of ``spec`` given the unshifted ``base_pose`` (named camera or override).

    Raises ``ValueError`` (from ``orbit_pose``) for a shift that cannot be honoured.
    """
    pose = spec.pose if spec.pose is not None else base_pose
    if spec.upright:
        pose = make_upright(pose)
    if not spec.has_shift:
        return np.asarray(pose, dtype=np.float32)
    center = np.asarray(spec.orbit_center if spec.orbit_center is not None else default_center, dtype=np.float64)
    if np.linalg.norm(np.asarray(pose, dtype=np.float64)[:3, 3] - center) < 1e-6:
        raise ValueError("camera sits on its orbit centre; choose another orbit_center")
    return orbit_pose(pose, center, spec.azimuth_deg, spec.elevation_deg, spec.distance_scale)
