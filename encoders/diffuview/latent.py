"""Pluggable image <-> latent codecs for DiffuView's multi-view diffusion.

Every codec maps images ``[B, 3, H, W]`` in ``[0, 1]`` to latents ``[B, C, h, w]`` (roughly unit scale) and back:

* ``PixelLatent`` — the image itself at a low resolution (e.g. 32x32), in ``[-1, 1]``: no training, CPU quick preset.
* ``TinyAutoencoder`` — a small conv autoencoder (4x down by default) trained here with ``train_autoencoder``.
* ``DiffusersVAELatent`` — a diffusers ``AutoencoderKL`` loaded from a local directory (frozen; never downloads).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn


class LatentCodec(nn.Module):
    """Interface: ``encode(rgb [B,3,H,W] in [0,1]) -> [B,C,h,w]``, ``decode(z) -> [B,3,h*f,w*f] in [0,1]``."""

    latent_channels: int

    def latent_hw(self, height: int, width: int) -> tuple[int, int]:
        raise NotImplementedError

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class PixelLatent(LatentCodec):
    """Pixels as latents: resize to ``resolution`` (square) and map ``[0, 1] -> [-1, 1]``; decoding maps back."""

    def __init__(self, resolution: int = 32):
        super().__init__()
        if resolution <= 0:
            raise ValueError(f"resolution must be positive, got {resolution}")
        self.resolution = resolution
        self.latent_channels = 3

    def latent_hw(self, height: int, width: int) -> tuple[int, int]:
        return self.resolution, self.resolution

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        if rgb.shape[-2:] != (self.resolution, self.resolution):
            rgb = F.interpolate(
                rgb, size=(self.resolution,) * 2, mode="bilinear", antialias=True, align_corners=False
            )
        return rgb * 2.0 - 1.0

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        return ((latent + 1.0) * 0.5).clamp(0.0, 1.0)


def _conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GroupNorm(min(8, cout), cout), nn.SiLU())


class TinyAutoencoder(LatentCodec):
    """Small conv autoencoder: ``downsample`` in {1, 2, 4, 8}, ``latent_channels`` channels, unit-scaled latents.

    ``scaling`` (a buffer) divides the raw latent so latents are roughly unit variance; ``train_autoencoder`` sets
    it from the data after training, as Stable Diffusion's ``scaling_factor`` does.
    """

    def __init__(self, latent_channels: int = 4, hidden: int = 32, downsample: int = 4):
        super().__init__()
        if downsample not in (1, 2, 4, 8):
            raise ValueError(f"downsample must be 1, 2, 4 or 8, got {downsample}")
        self.latent_channels = latent_channels
        self.downsample = downsample
        n_down = downsample.bit_length() - 1
        enc = [_conv_block(3, hidden)]
        for _ in range(n_down):
            enc.append(_conv_block(hidden, hidden, stride=2))
        enc.append(nn.Conv2d(hidden, latent_channels, 3, 1, 1))
        self.encoder = nn.Sequential(*enc)
        dec = [_conv_block(latent_channels, hidden)]
        for _ in range(n_down):
            dec += [nn.Upsample(scale_factor=2, mode="nearest"), _conv_block(hidden, hidden)]
        dec.append(nn.Conv2d(hidden, 3, 3, 1, 1))
        self.decoder = nn.Sequential(*dec)
        self.register_buffer("scaling", torch.ones(()))

    def latent_hw(self, height: int, width: int) -> tuple[int, int]:
        if height % self.downsample or width % self.downsample:
            raise ValueError(
                f"image size {(height, width)} must be divisible by downsample={self.downsample}"
            )
        return height // self.downsample, width // self.downsample

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        self.latent_hw(*rgb.shape[-2:])
        return self.encoder(rgb * 2.0 - 1.0) / self.scaling

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.decoder(latent * self.scaling))


def train_autoencoder(
    model: TinyAutoencoder,
    images: torch.Tensor,
    steps: int = 200,
    lr: float = 2e-3,
    batch_size: int = 32,
    seed: int = 0,
) -> list[float]:
    """Fit ``model`` to ``images`` ``[N, 3, H, W]`` in ``[0, 1]`` (MSE); returns the per-step losses.

    Afterwards ``model.scaling`` is set to the std of the raw latents of (up to 256 of) the images.
    """
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be [N, 3, H, W], got {tuple(images.shape)}")
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    model.train()
    model.scaling.fill_(1.0)
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, images.shape[0], (min(batch_size, images.shape[0]),), generator=gen)
        batch = images[idx].to(model.scaling.device)
        loss = F.mse_loss(model.decode(model.encode(batch)), batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    model.eval()
    with torch.no_grad():
        raw = model.encode(images[:256].to(model.scaling.device))
        model.scaling.fill_(raw.std().clamp_min(1e-3))
    return losses


class DiffusersVAELatent(LatentCodec):
    """A frozen diffusers ``AutoencoderKL`` (e.g. Stable Diffusion's VAE) as codec; build with ``from_local_path``.

    Encoding takes the posterior mode times ``config.scaling_factor`` (deterministic); decoding inverts it.
    """

    def __init__(self, vae):
        super().__init__()
        self.vae = vae.eval().requires_grad_(False)
        self.latent_channels = int(vae.config.latent_channels)
        self.downsample = 2 ** (len(vae.config.block_out_channels) - 1)
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", 1.0) or 1.0)

    @classmethod
    def from_local_path(cls, path: str | Path, subfolder: str | None = None) -> DiffusersVAELatent:
        """Load ``AutoencoderKL`` from a local directory (with ``config.json`` + weights); never downloads."""
        root = Path(path)
        folder = root / subfolder if subfolder else root
        if not (folder / "config.json").is_file():
            raise FileNotFoundError(
                f"no diffusers AutoencoderKL at {folder} (expected config.json and weights there); "
                "pretrained VAEs are not downloaded at run time: copy one to a local directory first"
            )
        from diffusers import AutoencoderKL

        vae = AutoencoderKL.from_pretrained(str(root), subfolder=subfolder, local_files_only=True)
        return cls(vae)

    def latent_hw(self, height: int, width: int) -> tuple[int, int]:
        if height % self.downsample or width % self.downsample:
            raise ValueError(f"image size {(height, width)} must be divisible by {self.downsample}")
        return height // self.downsample, width // self.downsample

    def encode(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(rgb * 2.0 - 1.0).latent_dist.mode() * self.scaling_factor

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        return ((self.vae.decode(latent / self.scaling_factor).sample + 1.0) * 0.5).clamp(0.0, 1.0)
