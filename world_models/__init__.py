"""Auxiliary world models for rl4d: Gaussians, the splatting renderer, the Gaussian regressor, the deformable MLP
and DP4's dynamic Gaussian world model loss (see docs/world_models.md).

The names below load on first use (PEP 562): ``import world_models.gaussian_renderer`` needs only torch and
tensordict, not TorchRL (which the loss module imports), so the renderer can be checked on a bare GPU machine.
"""

from __future__ import annotations

from common.lazy_exports import lazy_exports

_EXPORTS = {
    "DeformationMLP": "world_models.deformation",
    "DynamicGaussianWorldModelLoss": "world_models.dgwm_loss",
    "GaussianRegressor": "world_models.gaussian_regressor",
    "PositionalEncoding": "world_models.gaussian_regressor",
    "HAS_GSPLAT": "world_models.gaussian_renderer",
    "project_gaussians": "world_models.gaussian_renderer",
    "render_gaussians": "world_models.gaussian_renderer",
    "Gaussians": "world_models.gaussians",
    "covariance_from_scale_rotation": "world_models.gaussians",
    "quaternion_to_rotation_matrix": "world_models.gaussians",
}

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


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
