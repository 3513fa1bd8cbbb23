"""The pretrained multi-view UNet as a single-view visual encoder (DiffuView stage 2, following VPP).

ONE forward pass, no iterative denoising: the deployed camera is the single clean source view (N = 1, its own
image, depth and Plücker map — relative to itself, so the map depends only on the intrinsics, not on where the
camera stands), optionally with one target slot at the same camera (M = 1) whose latent is the view's own latent
noised to the fixed small ``timestep`` with a fixed noise draw (``target_noise='zeros'`` scales it without noise).
The multi-scale outputs of the UNet's up-sampling levels are returned, coarse to fine, as ``[B, C_i, h_i, w_i]``
(taken from the target slot when there is one, else from the source view).
"""

from __future__ import annotations

import torch
from torch import nn

from encoders.diffuview.pretraining import MultiViewDiffusion


class DiffuViewUNetEncoder(nn.Module):
    """Multi-scale features from one UNet pass over one RGB-D view.

    Args:
        model: a (pretrained) ``MultiViewDiffusion``.
        timestep: the fixed diffusion timestep given to the UNet (small: the input is (almost) clean).
        use_target_slot: add a same-camera target view (M = 1) as in pretraining; ``False`` runs N = 1, M = 0.
        target_noise: ``"zeros"`` (deterministic, no noise) or ``"fixed"`` (one noise draw fixed at build time,
            seed ``noise_seed``) for the target slot.
        freeze: freeze the whole model (eval mode, no gradients; the default). ``False`` fine-tunes it.
        levels: indices into the up-sampling levels to return (default all).
    """

    def __init__(
        self,
        model: MultiViewDiffusion,
        timestep: int = 10,
        use_target_slot: bool = False,
        target_noise: str = "zeros",
        freeze: bool = True,
        levels: list[int] | None = None,
        noise_seed: int = 0,
    ):
        super().__init__()
        if target_noise not in ("zeros", "fixed"):
            raise ValueError(f"target_noise must be 'zeros' or 'fixed', got {target_noise!r}")
        n_train = model.noise_scheduler.config.num_train_timesteps
        if not 0 <= timestep < n_train:
            raise ValueError(f"timestep must be in [0, {n_train}), got {timestep}")
        self.model = model
        self.timestep, self.use_target_slot, self.target_noise = timestep, use_target_slot, target_noise
        self.noise_seed = noise_seed
        self.freeze = freeze
        all_levels = list(range(len(model.unet.feature_channels)))
        self.levels = all_levels if levels is None else list(levels)
        if any(lvl not in all_levels for lvl in self.levels):
            raise ValueError(f"levels must be drawn from {all_levels}, got {levels}")
        self.feature_channels = [model.unet.feature_channels[lvl] for lvl in self.levels]
        if freeze:
            self.model.requires_grad_(False).eval()

    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze:
            self.model.eval()
        return self

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor
    ) -> list[torch.Tensor]:
        """rgb ``[B, 3, H, W]`` / ``[B, H, W, 3]`` (uint8 or float), depth ``[B, H, W]``, intrinsics ``[B, 3, 3]``,
        extrinsics ``[B, 4, 4]`` -> list of ``[B, C_i, h_i, w_i]`` (coarse to fine)."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze):
            return self._features(rgb, depth, intrinsics, extrinsics)

    def _features(self, rgb, depth, intrinsics, extrinsics) -> list[torch.Tensor]:
        model = self.model
        views = {
            "rgb": rgb.unsqueeze(1),
            "depth": depth.unsqueeze(1),
            "intrinsics": intrinsics.unsqueeze(1),
            "extrinsics": extrinsics.unsqueeze(1),
        }
        src = model.prepare_views(views)
        b = src["rgb"].shape[0]
        z = model.encode_latents(src["rgb"])  # [B, 1, C, h, w]
        latent_hw = tuple(z.shape[-2:])
        dev = z.device
        t = torch.full((b,), self.timestep, device=dev, dtype=torch.long)
        if self.use_target_slot:
            cond = model.condition(src, src["intrinsics"], src["extrinsics"], latent_hw)
            if self.target_noise == "zeros":
                noise = torch.zeros_like(z)
            else:
                gen = torch.Generator().manual_seed(self.noise_seed)
                noise = torch.randn(z.shape[1:], generator=gen).to(dev).expand_as(z)
            noisy = model.noise_scheduler.add_noise(z.flatten(1), noise.flatten(1), t).view_as(z)
            x = torch.cat([z, noisy], 1) + cond
            is_source = torch.tensor([[True, False]], device=dev).expand(b, 2)
            view = 1
        else:
            empty_k = src["intrinsics"][:, :0]
            empty_t = src["extrinsics"][:, :0]
            x = z + model.condition(src, empty_k, empty_t, latent_hw)
            is_source = torch.ones(b, 1, dtype=torch.bool, device=dev)
            view = 0
        _, features = model.unet(x, t, is_source, return_features=True)
        return [features[lvl][:, view] for lvl in self.levels]
