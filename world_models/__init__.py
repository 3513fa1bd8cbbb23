"""Auxiliary world models for rl4d: Gaussians, the splatting renderer, the Gaussian regressor, the deformable MLP
and DP4's dynamic Gaussian world model loss (see docs/world_models.md)."""

from world_models.gaussians import Gaussians
from world_models.gaussian_renderer import render_gaussians

__all__ = ["Gaussians", "render_gaussians"]
