"""Random pretraining cameras for DiffuView's multi-view data: where they may be and how they are drawn.

Cameras look at a target point (default: the task's workspace-box centre) from a random azimuth / elevation /
distance (``CameraRanges``; per-suite defaults in :func:`default_camera_ranges`); :func:`sample_camera_poses` turns
a seeded generator into upright look-at poses ``[V, 4, 4]`` (camera-to-world, OpenCV; docs/CONVENTIONS.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from common.camera_geometry import look_at
from envs.tasks import get_task

__all__ = ["CameraRanges", "default_camera_ranges", "sample_camera_poses"]


@dataclasses.dataclass(frozen=True)
class CameraRanges:
    """Where random pretraining cameras may be (all bounds inclusive, sampled uniformly in these units).

    Attributes:
        azimuth_deg: ``(lo, hi)`` azimuth about the world z axis through the target; with ``azimuth_relative`` it is
            an offset from the default camera's azimuth (``(-90, 90)`` = the default view +- 90 deg), else absolute
            (``(0, 360)`` = all around; 0 = camera on the +x side, counter-clockwise seen from above).
        azimuth_relative: see ``azimuth_deg``.
        elevation_deg: ``(lo, hi)`` angle of the camera above the horizontal plane through the target, in (-90, 90).
        distance_scale: ``(lo, hi)`` camera-to-target distance as a multiple of the default camera's distance.
        target: xyz the cameras look at (world, metres); ``None`` = the task's workspace-box centre.
        target_jitter: half-width (metres) of a uniform cube around ``target`` from which each view's look-at point
            is drawn (0 = every view looks exactly at the target).
        fovy: vertical field of view in degrees; ``None`` = the default camera's.
    """

    azimuth_deg: tuple[float, float] = (-90.0, 90.0)
    azimuth_relative: bool = True
    elevation_deg: tuple[float, float] = (15.0, 60.0)
    distance_scale: tuple[float, float] = (0.8, 1.5)
    target: tuple[float, float, float] | None = None
    target_jitter: float = 0.0
    fovy: float | None = None

    def __post_init__(self) -> None:
        for name in ("azimuth_deg", "elevation_deg", "distance_scale"):
            value = getattr(self, name)
            try:
                lo, hi = (float(v) for v in value)
            except (TypeError, ValueError) as err:
                raise ValueError(
                    f"CameraRanges.{name} must be a (lo, hi) pair of numbers, got {value!r}"
                ) from err
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
                raise ValueError(f"CameraRanges.{name} must be finite with lo <= hi, got {value!r}")
            object.__setattr__(self, name, (lo, hi))
        az_lo, az_hi = self.azimuth_deg
        if az_hi - az_lo > 360.0:
            raise ValueError(f"CameraRanges.azimuth_deg spans more than 360 deg: {self.azimuth_deg}")
        el_lo, el_hi = self.elevation_deg
        if el_lo <= -90.0 or el_hi >= 90.0:
            raise ValueError(
                f"CameraRanges.elevation_deg must lie strictly inside (-90, 90) deg (a camera straight above or "
                f"below the target has no defined 'up'), got {self.elevation_deg}"
            )
        if self.distance_scale[0] <= 0.0:
            raise ValueError(f"CameraRanges.distance_scale must be > 0, got {self.distance_scale}")
        if self.target is not None:
            target = tuple(float(v) for v in self.target)
            if len(target) != 3 or not all(math.isfinite(v) for v in target):
                raise ValueError(
                    f"CameraRanges.target must be a finite xyz triple or None, got {self.target!r}"
                )
            object.__setattr__(self, "target", target)
        if not (math.isfinite(float(self.target_jitter)) and float(self.target_jitter) >= 0.0):
            raise ValueError(f"CameraRanges.target_jitter must be >= 0 metres, got {self.target_jitter}")
        if self.fovy is not None and not 0.0 < float(self.fovy) < 180.0:
            raise ValueError(f"CameraRanges.fovy must be in (0, 180) degrees or None, got {self.fovy}")

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


def default_camera_ranges(task: str) -> CameraRanges:
    """Per-suite defaults (chosen by looking at contact sheets, ``scripts/multiview_preview.py``).

    Both suites: the default camera's azimuth +- 90 deg (the robot stands on one side; views from behind it mostly
    show the arm), elevation 15-60 deg. MetaWorld: 0.7-1.2x the default camera's distance (``corner2`` is 1.8 m
    away with a 60 deg field of view; further out the table is a few pixels at 64x64), looking at the workspace
    centre. Adroit: 0.8-1.5x, looking at the workspace centre lowered to z = 0.2 m (between the table and the hand,
    so objects on the table are not at the image's bottom edge). ManiSkill: elevation 20-60 deg (lower views see
    past the floor's edge into empty space), 0.6-1.1x, looking at the workspace centre lowered to z = 0.1 m (the
    sensor's 90 deg field of view leaves the 4 cm cube a few pixels at 64x64 from further away).
    """
    spec = get_task(task)  # KeyError for an unknown task
    if spec.suite == "metaworld":
        return CameraRanges(distance_scale=(0.7, 1.2))
    if spec.suite == "adroit":
        cx, cy, _ = (float(v) for v in spec.workspace_center)
        return CameraRanges(distance_scale=(0.8, 1.5), target=(cx, cy, 0.2))
    if spec.suite == "maniskill":
        cx, cy, _ = (float(v) for v in spec.workspace_center)
        return CameraRanges(elevation_deg=(20.0, 60.0), distance_scale=(0.6, 1.1), target=(cx, cy, 0.1))
    return CameraRanges()


def sample_camera_poses(
    ranges: CameraRanges,
    num_views: int,
    rng: np.random.Generator,
    target: np.ndarray,
    base_azimuth_deg: float,
    base_distance: float,
) -> np.ndarray:
    """``num_views`` random upright look-at poses ``[V, 4, 4]`` (camera-to-world, OpenCV) around ``target``."""
    target = np.asarray(target, dtype=np.float64)
    az = rng.uniform(*ranges.azimuth_deg, size=num_views)
    if ranges.azimuth_relative:
        az = az + base_azimuth_deg
    el = rng.uniform(*ranges.elevation_deg, size=num_views)
    dist = rng.uniform(*ranges.distance_scale, size=num_views) * base_distance
    jitter = rng.uniform(-1.0, 1.0, size=(num_views, 3)) * float(ranges.target_jitter)
    poses = np.empty((num_views, 4, 4), dtype=np.float32)
    for v in range(num_views):
        a, e = math.radians(az[v]), math.radians(el[v])
        direction = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        look = target + jitter[v]
        poses[v] = look_at(look + dist[v] * direction, look)
    return poses
