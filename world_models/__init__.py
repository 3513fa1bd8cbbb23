"""Auxiliary world models for rl4d: Gaussians, the splatting renderer, the Gaussian regressor, the deformable MLP
and DP4's dynamic Gaussian world model loss (see docs/world_models.md)."""

from world_models.deformation import DeformationMLP
from world_models.dgwm_loss import DynamicGaussianWorldModelLoss
from world_models.gaussian_regressor import GaussianRegressor, PositionalEncoding
from world_models.gaussian_renderer import HAS_GSPLAT, project_gaussians, render_gaussians
from world_models.gaussians import Gaussians, covariance_from_scale_rotation, quaternion_to_rotation_matrix

__all__ = [
    "HAS_GSPLAT",
    "DeformationMLP",
    "DynamicGaussianWorldModelLoss",
    "GaussianRegressor",
    "Gaussians",
    "PositionalEncoding",
    "covariance_from_scale_rotation",
    "project_gaussians",
    "quaternion_to_rotation_matrix",
    "render_gaussians",
]
