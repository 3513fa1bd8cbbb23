"""DiffuView stage 1: multi-view diffusion pretraining ``p(O_target | O_sources, P_sources, P_targets)``.

``MultiViewDiffusion`` owns the latent codec, the geometric conditioner and the multi-view UNet:

* ``loss(batch)``: per batch draw N in ``[min_sources, max_sources]`` (at most V - 1), shuffle the views of every
  sample, take the first N as clean sources and the rest as targets; noise the target latents (diffusers
  ``DDPMScheduler``), add the conditioning (sources: own image/depth + Plücker; targets: sources warped into them
  + Plücker), and regress the noise on the target views. Returns ``{"loss_mv_diffusion": ...}``.
* ``sample(sources, target_cameras, steps)``: DDIM (diffusers ``DDIMScheduler``) generation of target views.
* ``warp_baseline`` (z-buffered warp of the sources, holes filled with their mean colour) and ``psnr`` for the
  held-out cross-view metric.

Batch format (``dict`` or ``TensorDict``): ``rgb`` (or ``pixels``) ``[B, V, 3, H, W]`` float in [0, 1] or uint8
(``[B, V, H, W, 3]`` is accepted too), ``depth [B, V, H, W]`` metric z-depth, ``intrinsics [B, V, 3, 3]``,
``extrinsics [B, V, 4, 4]`` (camera-to-world, OpenCV). Plücker rays are relative to the first source view.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule

from encoders.diffuview.conditioning import GeometryConditioner
from encoders.diffuview.geometry import plucker_rays, scale_intrinsics, warp_sources
from encoders.diffuview.latent import LatentCodec, PixelLatent
from encoders.diffuview.multiview_unet import MultiViewUNet, MultiViewUNetConfig


def images_to_float(rgb: torch.Tensor) -> torch.Tensor:
    """``[..., 3, H, W]`` or ``[..., H, W, 3]`` (uint8 or float in [0, 1]) -> float ``[..., 3, H, W]`` in [0, 1]."""
    if rgb.shape[-3] != 3 and rgb.shape[-1] == 3:
        rgb = rgb.movedim(-1, -3)
    if rgb.shape[-3] != 3:
        raise ValueError(f"images must be [..., 3, H, W] or [..., H, W, 3], got {tuple(rgb.shape)}")
    return rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()


def psnr(pred: torch.Tensor, target: torch.Tensor, max_val: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio (dB) per image over the last three dims ``[..., 3, H, W]``."""
    mse = (pred.float() - target.float()).square().flatten(-3).mean(-1)
    return 10.0 * torch.log10(max_val**2 / mse.clamp_min(1e-10))


def _get_images(views: Mapping) -> torch.Tensor:
    for key in ("rgb", "pixels"):
        if key in views.keys():  # noqa: SIM118 (TensorDict has no __contains__)
            return images_to_float(views[key])
    raise KeyError(f"views need an 'rgb' (or 'pixels') entry; got keys {list(views.keys())}")


class MultiViewDiffusion(nn.Module):
    """Conditional multi-view latent diffusion model (see the module docstring).

    Args:
        latent: image codec (default ``PixelLatent(32)``); frozen here (fit a ``TinyAutoencoder`` first with
            ``train_autoencoder``).
        unet: ``MultiViewUNetConfig`` (its ``in_channels`` is set to the codec's channels).
        image_size: ``(H, W)`` the images (and depth, with rescaled intrinsics) are resized to before conditioning
            and encoding; ``None`` keeps the input size. Generated views come out at this size.
        conditioner_hidden, use_plucker, use_warp, depth_scale: see ``GeometryConditioner``.
        min_sources, max_sources: range of N drawn per training batch (paper: 1..3).
        num_train_timesteps, prediction_type, beta_schedule: diffusers ``DDPMScheduler`` settings.
    """

    def __init__(
        self,
        latent: LatentCodec | None = None,
        unet: MultiViewUNetConfig | None = None,
        image_size: tuple[int, int] | None = None,
        conditioner_hidden: int = 32,
        use_plucker: bool = True,
        use_warp: bool = True,
        depth_scale: float = 1.0,
        min_sources: int = 1,
        max_sources: int = 3,
        num_train_timesteps: int = 1000,
        prediction_type: str = "epsilon",
        beta_schedule: str = "squaredcos_cap_v2",
    ):
        super().__init__()
        if not 1 <= min_sources <= max_sources:
            raise ValueError(f"need 1 <= min_sources <= max_sources, got {min_sources}, {max_sources}")
        self.latent = (latent if latent is not None else PixelLatent(32)).requires_grad_(False)
        channels = self.latent.latent_channels
        cfg = dataclasses.replace(unet or MultiViewUNetConfig(), in_channels=channels, out_channels=channels)
        self.unet = MultiViewUNet(cfg)
        self.conditioner = GeometryConditioner(
            self.latent.latent_channels, conditioner_hidden, use_plucker, use_warp, depth_scale
        )
        self.image_size = tuple(image_size) if image_size is not None else None
        self.min_sources, self.max_sources = min_sources, max_sources
        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=num_train_timesteps,
            beta_schedule=beta_schedule,
            prediction_type=prediction_type,
            clip_sample=False,
        )

    # ----------------------------------------------------------------- inputs
    def prepare_views(self, views: Mapping) -> dict[str, torch.Tensor]:
        """Float images, depth and intrinsics resized to ``image_size`` (intrinsics rescaled accordingly)."""
        rgb = _get_images(views)
        depth = views["depth"].float()
        k = views["intrinsics"].float()
        if self.image_size is not None and tuple(rgb.shape[-2:]) != self.image_size:
            lead = rgb.shape[:-3]
            k = scale_intrinsics(k, tuple(rgb.shape[-2:]), self.image_size)
            rgb = F.interpolate(
                rgb.flatten(0, -4), size=self.image_size, mode="bilinear", antialias=True, align_corners=False
            ).unflatten(0, lead)
            depth = (
                F.interpolate(depth.flatten(0, -3).unsqueeze(1), size=self.image_size, mode="nearest")
                .squeeze(1)
                .unflatten(0, lead)
            )
        return {"rgb": rgb, "depth": depth, "intrinsics": k, "extrinsics": views["extrinsics"].float()}

    def resize_images(self, rgb: torch.Tensor) -> torch.Tensor:
        """Ground-truth images ``[B, V, 3, H, W]`` at the resolution ``sample``/``warp_baseline`` return."""
        rgb = images_to_float(rgb)
        if self.image_size is None or tuple(rgb.shape[-2:]) == self.image_size:
            return rgb
        return F.interpolate(
            rgb.flatten(0, 1), size=self.image_size, mode="bilinear", antialias=True, align_corners=False
        ).unflatten(0, rgb.shape[:2])

    def encode_latents(self, rgb: torch.Tensor) -> torch.Tensor:
        """``[B, V, 3, H, W]`` -> ``[B, V, C, h, w]``; the codec is frozen (no gradients: a trainable encoder
        could collapse the latents and make denoising trivial). Train a ``TinyAutoencoder`` beforehand."""
        with torch.no_grad():
            return self.latent.encode(rgb.flatten(0, 1)).unflatten(0, rgb.shape[:2])

    def condition(self, src: dict, tgt_k: torch.Tensor, tgt_t: torch.Tensor, latent_hw) -> torch.Tensor:
        """Conditioning ``[B, N + M, C, h, w]`` for N prepared source views and M target cameras."""
        rgb_s, depth_s, k_s, t_s = src["rgb"], src["depth"], src["intrinsics"], src["extrinsics"]
        b, n = rgb_s.shape[:2]
        m = tgt_t.shape[1]
        height, width = rgb_s.shape[-2:]
        k_all = torch.cat([k_s, tgt_k], dim=1)
        t_all = torch.cat([t_s, tgt_t], dim=1)
        plucker = plucker_rays(k_all, t_all, height, width, reference=t_s[:, 0])
        is_source = torch.arange(n + m, device=rgb_s.device).expand(b, -1) < n
        if m > 0:
            w_rgb, w_depth, w_mask = warp_sources(rgb_s, depth_s, k_s, t_s, tgt_k, tgt_t, (height, width))
            images, depths = torch.cat([rgb_s, w_rgb], 1), torch.cat([depth_s, w_depth], 1)
            masks = torch.cat([depth_s > 0, w_mask], 1)
        else:
            images, depths, masks = rgb_s, depth_s, depth_s > 0
        return self.conditioner(images, depths, masks, plucker, is_source, latent_hw)

    # ----------------------------------------------------------------- training
    def loss(self, batch: Mapping, generator: torch.Generator | None = None) -> TensorDict:
        """Noise-prediction loss on the target views of a multi-view batch (see the module docstring)."""
        views = self.prepare_views(batch)
        b, v = views["rgb"].shape[:2]
        if v < 2:
            raise ValueError(f"pretraining needs at least 2 views per sample, got V={v}")
        dev = views["rgb"].device
        n = int(torch.randint(self.min_sources, min(self.max_sources, v - 1) + 1, (1,), generator=generator))
        perm = torch.argsort(torch.rand(b, v, generator=generator), dim=1).to(dev)

        def take(x, idx):
            return torch.gather(x, 1, idx.view(b, -1, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:]))

        views = {k: take(x, perm) for k, x in views.items()}
        src = {k: x[:, :n] for k, x in views.items()}
        z0 = self.encode_latents(views["rgb"])
        latent_hw = tuple(z0.shape[-2:])
        cond = self.condition(src, views["intrinsics"][:, n:], views["extrinsics"][:, n:], latent_hw)
        t = torch.randint(0, self.noise_scheduler.config.num_train_timesteps, (b,), generator=generator).to(
            dev
        )
        noise = torch.randn(z0[:, n:].shape, generator=generator).to(dev)
        tgt0 = z0[:, n:]
        noisy = self.noise_scheduler.add_noise(tgt0.flatten(1), noise.flatten(1), t).view_as(tgt0)
        x = torch.cat([z0[:, :n], noisy], 1) + cond
        is_source = torch.arange(v, device=dev).expand(b, -1) < n
        pred = self.unet(x, t, is_source)[:, n:]
        if self.noise_scheduler.config.prediction_type == "epsilon":
            target = noise
        elif self.noise_scheduler.config.prediction_type == "sample":
            target = tgt0
        else:  # v_prediction
            target = self.noise_scheduler.get_velocity(tgt0.flatten(1), noise.flatten(1), t).view_as(tgt0)
        loss = F.mse_loss(pred, target)
        return TensorDict({"loss_mv_diffusion": loss, "num_sources": torch.tensor(n)}, batch_size=[])

    # ----------------------------------------------------------------- sampling
    @torch.no_grad()
    def sample(
        self,
        sources: Mapping,
        target_cameras: Mapping,
        steps: int = 20,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Generate target views ``[B, M, 3, H, W]`` in [0, 1] (at ``image_size``) with DDIM (eta = 0).

        ``sources``: ``rgb``/``pixels``, ``depth``, ``intrinsics``, ``extrinsics`` with ``[B, N, ...]``;
        ``target_cameras``: ``intrinsics [B, M, 3, 3]`` (for the source image size) and ``extrinsics [B, M, 4, 4]``.
        """
        src = self.prepare_views(sources)
        tgt_k, tgt_t = self._target_cameras(sources, target_cameras)
        b, n = src["rgb"].shape[:2]
        m = tgt_t.shape[1]
        z_src = self.encode_latents(src["rgb"])
        latent_hw = tuple(z_src.shape[-2:])
        cond = self.condition(src, tgt_k, tgt_t, latent_hw)
        dev = z_src.device
        latents = torch.randn((b, m, *z_src.shape[2:]), generator=generator).to(dev)
        ddim = DDIMScheduler.from_config(self.noise_scheduler.config)
        ddim.set_timesteps(steps, device=dev)
        is_source = torch.arange(n + m, device=dev).expand(b, -1) < n
        for t in ddim.timesteps:
            x = torch.cat([z_src, latents], 1) + cond
            pred = self.unet(x, t.expand(b), is_source)[:, n:]
            latents = ddim.step(pred.flatten(0, 1), t, latents.flatten(0, 1)).prev_sample.view_as(latents)
        images = self.latent.decode(latents.flatten(0, 1))
        if tuple(images.shape[-2:]) != tuple(src["rgb"].shape[-2:]):
            images = F.interpolate(images, size=src["rgb"].shape[-2:], mode="bilinear", align_corners=False)
        return images.unflatten(0, (b, m)).clamp(0.0, 1.0)

    def _target_cameras(self, sources: Mapping, target_cameras: Mapping):
        tgt_k = target_cameras["intrinsics"].float()
        if self.image_size is not None:
            tgt_k = scale_intrinsics(tgt_k, tuple(_get_images(sources).shape[-2:]), self.image_size)
        return tgt_k, target_cameras["extrinsics"].float()

    @torch.no_grad()
    def warp_baseline(self, sources: Mapping, target_cameras: Mapping) -> torch.Tensor:
        """Target views ``[B, M, 3, H, W]`` from z-buffered warping of all sources; holes get the sources' mean
        colour (per sample). The reference a generative model must beat on held-out views."""
        src = self.prepare_views(sources)
        tgt_k, tgt_t = self._target_cameras(sources, target_cameras)
        rgb, _, mask = warp_sources(
            src["rgb"], src["depth"], src["intrinsics"], src["extrinsics"], tgt_k, tgt_t
        )
        mean = src["rgb"].mean(dim=(1, 3, 4))[:, None, :, None, None]
        return torch.where(mask.unsqueeze(2), rgb, mean.expand_as(rgb))


class MultiViewDiffusionLoss(LossModule):
    """TorchRL ``LossModule`` around ``MultiViewDiffusion.loss`` for the trainer.

    Reads ``rgb`` (or ``pixels``), ``depth``, ``intrinsics``, ``extrinsics`` from ``prefix`` (``()`` = top level,
    e.g. ``("obs",)`` for nested keys) of a ``[B]`` TensorDict with a view dimension; writes ``loss_mv_diffusion``
    and the diagnostic ``num_sources``.
    """

    def __init__(self, model: MultiViewDiffusion, prefix: tuple[str, ...] = ()):
        super().__init__()
        self.model = model
        self.prefix = tuple(prefix)

    def forward(self, tensordict: TensorDict) -> TensorDict:
        views = tensordict.get(self.prefix) if self.prefix else tensordict
        return self.model.loss(views)


@torch.no_grad()
def evaluate_cross_view(
    model: MultiViewDiffusion, batch: Mapping, num_sources: int = 1, steps: int = 20, seed: int = 0
) -> dict[str, float]:
    """Held-out cross-view metric: the first ``num_sources`` views are sources, the rest are generated.

    Returns mean PSNR (dB) of the diffusion samples and of ``warp_baseline`` against the ground-truth targets.
    """
    views = batch["rgb"] if "rgb" in batch.keys() else batch["pixels"]  # noqa: SIM118 (TensorDict)
    if not 1 <= num_sources < views.shape[1]:
        raise ValueError(f"num_sources must be in [1, V-1] = [1, {views.shape[1] - 1}], got {num_sources}")
    src = {k: batch[k][:, :num_sources] for k in batch.keys()}  # noqa: SIM118
    tgt = {k: batch[k][:, num_sources:] for k in batch.keys()}  # noqa: SIM118
    gt = model.resize_images(_get_images(tgt))
    generated = model.sample(src, tgt, steps=steps, generator=torch.Generator().manual_seed(seed))
    warped = model.warp_baseline(src, tgt)
    return {"psnr_diffusion": psnr(generated, gt).mean().item(), "psnr_warp": psnr(warped, gt).mean().item()}
