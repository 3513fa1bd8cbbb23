"""Geometric conditioning CNN: ``z_view = E(I) + CNN(image, depth, mask, Plücker)`` (DiffuView, Sec. "Geometric
Condition Encoding").

Source views feed their own image and depth; target views feed the source views warped into them (warped RGB,
warped depth, hole mask) plus their own Plücker map. The CNN maps full-resolution inputs ``[B, 11, H, W]`` to the
latent's channels and spatial size (strided convs, then area resize for non-power-of-two ratios). The last conv is
zero-initialised so an untrained conditioner leaves the latents unchanged (ControlNet-style).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class GeometryConditioner(nn.Module):
    """Light CNN over ``[rgb (3), depth (1), valid mask (1), Plücker (6)]`` -> ``[B, latent_channels, h, w]``.

    Args:
        latent_channels: channels of the latent it is added to.
        hidden: conv width.
        use_plucker: ablation flag; ``False`` drops the 6 Plücker channels.
        use_warp: ablation flag; ``False`` zeroes the image/depth/mask inputs of *target* views (no warp features);
            source views keep their own image and depth.
        depth_scale: depth is multiplied by this (metres -> roughly unit range).
    """

    def __init__(
        self,
        latent_channels: int,
        hidden: int = 32,
        use_plucker: bool = True,
        use_warp: bool = True,
        depth_scale: float = 1.0,
    ):
        super().__init__()
        self.use_plucker, self.use_warp, self.depth_scale = use_plucker, use_warp, depth_scale
        self.in_channels = 5 + (6 if use_plucker else 0)
        self.stem = nn.Sequential(nn.Conv2d(self.in_channels, hidden, 3, 1, 1), nn.SiLU())
        self.down = (
            nn.ModuleList()
        )  # built lazily per downsampling factor would break state_dicts: fixed max 3
        for _ in range(3):
            self.down.append(nn.Sequential(nn.Conv2d(hidden, hidden, 3, 2, 1), nn.SiLU()))
        self.mid = nn.Sequential(nn.Conv2d(hidden, hidden, 3, 1, 1), nn.SiLU())
        self.out = nn.Conv2d(hidden, latent_channels, 3, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(
        self,
        image: torch.Tensor,
        depth: torch.Tensor,
        mask: torch.Tensor,
        plucker: torch.Tensor,
        is_source: torch.Tensor,
        latent_hw: tuple[int, int],
    ) -> torch.Tensor:
        """All inputs have leading dims ``[B, V]``: image ``[B,V,3,H,W]`` in [0,1], depth/mask ``[B,V,H,W]``,
        plucker ``[B,V,6,H,W]``, is_source ``[B,V]`` bool. Returns ``[B, V, latent_channels, h, w]``."""
        lead = image.shape[:2]
        geo = [image * 2.0 - 1.0, (depth * self.depth_scale).unsqueeze(2), mask.to(image.dtype).unsqueeze(2)]
        x = torch.cat(geo, dim=2)
        if not self.use_warp:
            x = x * is_source.to(x.dtype)[:, :, None, None, None]
        if self.use_plucker:
            x = torch.cat([x, plucker.to(x.dtype)], dim=2)
        x = x.flatten(0, 1)
        x = self.stem(x)
        ratio = max(1, min(x.shape[-2] // latent_hw[0], x.shape[-1] // latent_hw[1]))
        for block in self.down[: min(3, int(math.log2(ratio)))]:
            x = block(x)
        if tuple(x.shape[-2:]) != tuple(latent_hw):
            x = F.interpolate(x, size=latent_hw, mode="area" if x.shape[-1] > latent_hw[1] else "bilinear")
        x = self.out(self.mid(x))
        return x.unflatten(0, lead)
