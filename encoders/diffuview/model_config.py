"""``MultiViewModelConfig``: the architecture of a ``MultiViewDiffusion`` as one typed, JSON-able config.

Stage 1 (``recipes/diffuview_pretrain.py``) saves it in its ``config.json`` (field ``model``); stage 2
(``agents/diffuview.py``) rebuilds the same network from it before loading the pretrained weights, so the two
stages cannot silently disagree about widths, latent size or ablation switches.

``max_depth`` is applied to every depth map before the model sees it (``clip_depth``): MetaWorld renders a far floor
up to ~85 m, which would swamp the conditioner's depth channel and be warped as if it were real geometry; depths
beyond ``max_depth`` become 0 (= invalid, a hole for the warp).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

LATENTS = ("pixel", "sd_vae")


@dataclass
class MultiViewModelConfig:
    """Sizes and switches of ``MultiViewDiffusion`` (defaults: the CPU quick model, 32x32 pixel latents)."""

    latent: str = "pixel"
    """``pixel`` (``PixelLatent``, CPU) or ``sd_vae`` (a local diffusers VAE at ``vae_path``)."""
    latent_resolution: int = 32
    vae_path: str | None = None
    image_size: tuple[int, int] = (32, 32)
    """images (and depth, with rescaled intrinsics) are resized to this before conditioning."""
    channels: tuple[int, ...] = (32, 64, 64)
    attention_levels: tuple[bool, ...] = (False, True, True)
    layers_per_level: int = 1
    num_heads: int = 4
    conditioner_hidden: int = 32
    use_plucker: bool = True
    use_warp: bool = True
    depth_scale: float = 1.0
    max_depth: float = 3.0
    """depths beyond this (metres) are marked invalid (0)."""
    min_sources: int = 1
    max_sources: int = 3
    num_train_timesteps: int = 1000
    prediction_type: str = "sample"
    """x0 prediction: at CPU lengths epsilon prediction does not learn to sample (docs/diffuview.md)."""

    def __post_init__(self) -> None:
        self.image_size = tuple(int(s) for s in self.image_size)
        self.channels = tuple(int(c) for c in self.channels)
        self.attention_levels = tuple(bool(a) for a in self.attention_levels)
        if self.latent not in LATENTS:
            raise ValueError(f"model.latent must be one of {LATENTS}, got {self.latent!r}")
        if self.latent == "sd_vae" and not self.vae_path:
            raise ValueError("model.latent='sd_vae' needs model.vae_path (a local diffusers VAE directory)")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise ValueError(f"model.image_size must be (H, W) with both >= 8, got {self.image_size}")
        if len(self.attention_levels) != len(self.channels):
            raise ValueError(
                f"model.attention_levels ({len(self.attention_levels)}) must have one entry per level of "
                f"model.channels ({len(self.channels)})"
            )
        if self.prediction_type not in ("epsilon", "sample", "v_prediction"):
            raise ValueError(
                f"model.prediction_type must be epsilon, sample or v_prediction, got {self.prediction_type!r}"
            )
        if self.max_depth <= 0:
            raise ValueError(f"model.max_depth must be > 0, got {self.max_depth}")
        if not 1 <= self.min_sources <= self.max_sources:
            raise ValueError(f"need 1 <= model.min_sources <= model.max_sources, got {self.min_sources}, "
                             f"{self.max_sources}")

    @classmethod
    def quick(cls, **overrides) -> MultiViewModelConfig:
        """CPU: 32x32 pixel latents, channels 32/64/64 (1.3M-parameter UNet)."""
        return cls(**overrides)

    @classmethod
    def paper(cls, vae_path: str = "weights/sd-vae", **overrides) -> MultiViewModelConfig:
        """GPU: SD VAE latents of 256x256 images, wider UNet (the paper fine-tunes a large model at 512x512)."""
        base = {"latent": "sd_vae", "vae_path": vae_path, "image_size": (256, 256), "channels": (128, 256, 512, 512),
                    "attention_levels": (False, True, True, True), "layers_per_level": 2, "num_heads": 8,
                    "conditioner_hidden": 64}
        base.update(overrides)
        return cls(**base)

    def build(self):
        """A fresh ``MultiViewDiffusion`` with this architecture (random UNet weights)."""
        from encoders.diffuview.latent import DiffusersVAELatent, PixelLatent
        from encoders.diffuview.multiview_unet import MultiViewUNetConfig
        from encoders.diffuview.pretraining import MultiViewDiffusion

        if self.latent == "pixel":
            latent = PixelLatent(self.latent_resolution)
        else:
            latent = DiffusersVAELatent.from_local_path(self.vae_path)
        unet = MultiViewUNetConfig(channels=self.channels, attention_levels=self.attention_levels,
                                   layers_per_level=self.layers_per_level, num_heads=self.num_heads)
        return MultiViewDiffusion(
            latent, unet, image_size=self.image_size, conditioner_hidden=self.conditioner_hidden,
            use_plucker=self.use_plucker, use_warp=self.use_warp, depth_scale=self.depth_scale,
            min_sources=self.min_sources, max_sources=self.max_sources,
            num_train_timesteps=self.num_train_timesteps, prediction_type=self.prediction_type,
        )


def clip_depth(depth: torch.Tensor, max_depth: float) -> torch.Tensor:
    """Depth with values beyond ``max_depth`` (and non-finite ones) set to 0 (invalid)."""
    depth = depth.float()
    return torch.where(torch.isfinite(depth) & (depth <= max_depth), depth, torch.zeros_like(depth))
