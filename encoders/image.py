"""2D image encoder for the Diffusion Policy baseline: ResNet-18 with GroupNorm, trained from scratch.

``[..., H, W, 3]`` (uint8 RGB, or float in [0, 1]) -> ``[..., out_dim]``. Training mode takes a random
``crop_shape`` crop per image (augmentation); eval mode takes the centre crop, so both see the same size.
torchvision is not installed (and its PyPI wheel would replace the CPU torch), hence the compact ResNet here.
BatchNorm is replaced by GroupNorm (``channels // 16`` groups) as in Diffusion Policy, which behaves the same in
training and evaluation and with EMA weights.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _gn(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with GroupNorm, identity or 1x1-conv shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = _gn(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = _gn(c_out)
        self.shortcut = (
            nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), _gn(c_out))
            if stride != 1 or c_in != c_out else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class ResNet18GN(nn.Module):
    """ResNet-18 trunk ``[B, 3, H, W] -> [B, 512, H/32, W/32]`` (no classifier head)."""

    def __init__(self, widths: tuple[int, int, int, int] = (64, 128, 256, 512)):
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, widths[0], 7, 2, 3, bias=False), _gn(widths[0]), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        blocks = []
        c_in = widths[0]
        for i, w in enumerate(widths):
            stride = 1 if i == 0 else 2
            blocks += [BasicBlock(c_in, w, stride), BasicBlock(w, w, 1)]
            c_in = w
        self.blocks = nn.Sequential(*blocks)
        self.out_channels = c_in

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.stem(x))


class SpatialSoftmax(nn.Module):
    """``[B, C, H, W] -> [B, 2 * num_kp]``: expected (x, y) in [-1, 1] of each of ``num_kp`` learned keypoint maps."""

    def __init__(self, in_channels: int, num_kp: int = 32):
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_kp, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.keypoints(x)
        b, k, h, w = maps.shape
        attn = maps.flatten(2).softmax(dim=-1)  # [B, K, H*W]
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(h * w, 2)
        return (attn @ grid).reshape(b, 2 * k)


class ImageEncoder(nn.Module):
    """RGB image(s) ``[..., H, W, 3]`` -> features ``[..., out_dim]``.

    Args:
        crop_shape: (h, w) of the random (train) / centre (eval) crop; ``None`` disables cropping.
        out_dim: feature size after the final Linear.
        pool: "spatial_softmax" (Diffusion Policy / robomimic) or "avg" (global average pool).
        num_kp: keypoints of the spatial softmax.
    """

    def __init__(self, crop_shape: tuple[int, int] | None = (76, 76), out_dim: int = 64,
                 pool: str = "spatial_softmax", num_kp: int = 32):
        super().__init__()
        if pool not in ("spatial_softmax", "avg"):
            raise ValueError(f"pool must be 'spatial_softmax' or 'avg', got {pool!r}")
        self.crop_shape = tuple(crop_shape) if crop_shape is not None else None
        if pool == "spatial_softmax" and self.crop_shape is not None:
            h, w = self.crop_shape
            for _ in range(5):  # the trunk halves the resolution five times
                h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
            if h * w == 1:
                raise ValueError(
                    f"crop_shape {self.crop_shape} gives a 1x1 feature map, where a spatial softmax has no gradient; "
                    "use crops of at least 33 pixels on one side or pool='avg'"
                )
        self.trunk = ResNet18GN()
        c = self.trunk.out_channels
        if pool == "avg":
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            pooled = c
        else:
            self.pool = SpatialSoftmax(c, num_kp)
            pooled = 2 * num_kp
        self.head = nn.Linear(pooled, out_dim)
        self.out_dim = out_dim

    def crop(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W] -> [B, 3, h, w]``: random offsets per image in training, centre crop in eval."""
        if self.crop_shape is None:
            return x
        b, _, H, W = x.shape
        h, w = self.crop_shape
        if h > H or w > W:
            raise ValueError(f"crop_shape {self.crop_shape} is larger than the image ({H}, {W})")
        if not self.training:
            top, left = (H - h) // 2, (W - w) // 2
            return x[:, :, top: top + h, left: left + w]
        top = torch.randint(0, H - h + 1, (b,), device=x.device)
        left = torch.randint(0, W - w + 1, (b,), device=x.device)
        rows = (top[:, None] + torch.arange(h, device=x.device))[:, :, None]  # [B, h, 1]
        cols = (left[:, None] + torch.arange(w, device=x.device))[:, None, :]  # [B, 1, w]
        batch = torch.arange(b, device=x.device)[:, None, None]
        return x.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim < 3 or images.shape[-1] != 3:
            raise ValueError(f"images must be [..., H, W, 3] RGB, got {tuple(images.shape)}")
        lead = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:]).permute(0, 3, 1, 2)
        x = x.float() / 255.0 if not x.is_floating_point() else x.float()
        x = self.crop(x) * 2.0 - 1.0
        return self.head(self.pool(self.trunk(x))).reshape(*lead, self.out_dim)
