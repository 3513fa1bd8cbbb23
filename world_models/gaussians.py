"""A batch of 3D Gaussians (the scene representation of DP4's world model) and its geometry.

Conventions (shared by the renderer, the regressor and the deformation MLP):

* ``means``      ``[B, G, 3]`` world-frame centres, metres.
* ``quats``      ``[B, G, 4]`` rotations as unit quaternions in **wxyz** order (scalar first, like gsplat). The
  container normalises them on construction; the rotation maps the Gaussian's local axes to the world.
* ``scales``     ``[B, G, 3]`` positive standard deviations (metres) along the local axes. Use
  :meth:`Gaussians.from_log_scales` when a network predicts log-scales.
* ``opacities``  ``[B, G]`` in ``[0, 1]`` (``[B, G, 1]`` is accepted and squeezed).
* ``colors``     ``[B, G, 3]`` RGB in ``[0, 1]`` (no spherical harmonics: DP4 renders view-independent colour).

The world covariance is ``Sigma = R S S^T R^T`` with ``R`` from the quaternion and ``S = diag(scales)``.
A plain dataclass (not a tensorclass) keeps attribute access free in the renderer's hot path; use
:meth:`to_tensordict` / :meth:`from_tensordict` to store Gaussians in a batch TensorDict.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict

_FIELDS = ("means", "quats", "scales", "opacities", "colors")


def normalize_quaternion(quats: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` (wxyz); a zero quaternion becomes NaN-free (divides by ``eps``)."""
    return quats / quats.norm(dim=-1, keepdim=True).clamp_min(eps)


def quaternion_to_rotation_matrix(quats: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` from quaternions ``[..., 4]`` in wxyz order (normalised here)."""
    w, x, y, z = normalize_quaternion(quats).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(*quats.shape[:-1], 3, 3)


def quaternion_multiply(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``q1 * q2`` (wxyz, ``[..., 4]``): the rotation ``q2`` followed by ``q1``."""
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack(
        (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ),
        dim=-1,
    )


def axis_angle_to_quaternion(axis_angle: torch.Tensor) -> torch.Tensor:
    """Quaternions ``[..., 4]`` (wxyz) from rotation vectors ``[..., 3]`` (axis * angle, radians)."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(half)/angle -> 0.5 as angle -> 0; the Taylor form keeps the gradient finite at zero.
    small = angle < 1e-6
    factor = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(half) / angle.clamp_min(1e-6))
    return torch.cat([torch.cos(half), axis_angle * factor], dim=-1)


def covariance_from_scale_rotation(scales: torch.Tensor, quats: torch.Tensor) -> torch.Tensor:
    """World covariances ``R S S^T R^T``: ``[..., 3, 3]`` from scales ``[..., 3]`` and quaternions ``[..., 4]``."""
    rs = quaternion_to_rotation_matrix(quats) * scales.unsqueeze(-2)  # R @ diag(s): scales the columns
    return rs @ rs.transpose(-1, -2)


@dataclass
class Gaussians:
    """A batch ``[B]`` of ``G`` Gaussians each; see the module docstring for shapes and conventions."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor

    def __post_init__(self):
        if self.opacities.dim() == 3 and self.opacities.shape[-1] == 1:
            self.opacities = self.opacities.squeeze(-1)
        if self.means.dim() != 3 or self.means.shape[-1] != 3:
            raise ValueError(f"means must be [B, G, 3], got {tuple(self.means.shape)}")
        b, g = self.means.shape[:2]
        expected = {"quats": (b, g, 4), "scales": (b, g, 3), "opacities": (b, g), "colors": (b, g, 3)}
        for name, shape in expected.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"{name} must be {list(shape)} to match means, got {list(getattr(self, name).shape)}")
        self.quats = normalize_quaternion(self.quats)

    @classmethod
    def from_log_scales(cls, means, quats, log_scales, opacities, colors) -> Gaussians:
        """Build from log standard deviations (what an unconstrained network head predicts)."""
        return cls(means, quats, log_scales.exp(), opacities, colors)

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[1]

    @property
    def device(self) -> torch.device:
        return self.means.device

    def rotation_matrices(self) -> torch.Tensor:
        """``[B, G, 3, 3]`` local-to-world rotations."""
        return quaternion_to_rotation_matrix(self.quats)

    def covariances(self) -> torch.Tensor:
        """``[B, G, 3, 3]`` world covariances ``R S S^T R^T``."""
        return covariance_from_scale_rotation(self.scales, self.quats)

    def _map(self, fn) -> Gaussians:
        return Gaussians(*(fn(getattr(self, name)) for name in _FIELDS))

    def to(self, *args, **kwargs) -> Gaussians:
        return self._map(lambda t: t.to(*args, **kwargs))

    def detach(self) -> Gaussians:
        return self._map(torch.Tensor.detach)

    def index_batch(self, index) -> Gaussians:
        """Select scenes along the batch dimension (``index`` is an int tensor, slice or bool mask)."""
        out = self._map(lambda t: t[index])
        if out.means.dim() != 3:
            raise ValueError("index_batch must keep the batch dimension (use a slice or a 1-D index tensor)")
        return out

    def to_tensordict(self) -> TensorDict:
        """A ``TensorDict`` of batch size ``[B, G]`` with one entry per field."""
        return TensorDict({name: getattr(self, name) for name in _FIELDS}, batch_size=self.means.shape[:2])

    @classmethod
    def from_tensordict(cls, td) -> Gaussians:
        missing = [name for name in _FIELDS if name not in td.keys()]
        if missing:
            raise KeyError(f"TensorDict lacks Gaussian fields {missing}; it has {list(td.keys())}")
        return cls(*(td.get(name) for name in _FIELDS))


def random_gaussians(
    batch: int,
    num: int,
    center=(0.0, 0.0, 1.0),
    extent: float = 0.5,
    scale_range=(0.01, 0.05),
    generator: torch.Generator | None = None,
    dtype=torch.float32,
    device=None,
) -> Gaussians:
    """Random Gaussians in a cube (tests, benchmarks): uniform means, log-uniform scales, random rotations."""
    def rand(*shape):
        return torch.rand(*shape, generator=generator, dtype=dtype).to(device)

    means = (rand(batch, num, 3) - 0.5) * 2 * extent + torch.tensor(center, dtype=dtype, device=device)
    lo, hi = (torch.log(torch.tensor(float(v), dtype=dtype)) for v in scale_range)
    scales = torch.exp(lo + (hi - lo) * rand(batch, num, 3))
    quats = F.normalize(torch.randn(batch, num, 4, generator=generator, dtype=dtype).to(device), dim=-1)
    opacities = 0.2 + 0.75 * rand(batch, num)
    colors = rand(batch, num, 3)
    return Gaussians(means, quats, scales, opacities, colors)
