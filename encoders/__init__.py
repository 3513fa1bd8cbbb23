"""Observation encoders (import from the submodules, e.g. ``from encoders.point_cloud import PointCloudEncoder``)."""
