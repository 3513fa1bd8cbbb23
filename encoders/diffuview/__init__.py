"""DiffuView: multi-view diffusion pretraining as a 3D-aware visual backbone (see docs/diffuview.md)."""

from encoders.diffuview.conditioning import GeometryConditioner
from encoders.diffuview.geometry import (
    plucker_rays,
    project_depth_to_camera,
    relative_poses,
    scale_intrinsics,
    splat_points,
    warp_rgbd,
    warp_sources,
)
from encoders.diffuview.latent import (
    DiffusersVAELatent,
    LatentCodec,
    PixelLatent,
    TinyAutoencoder,
    train_autoencoder,
)
from encoders.diffuview.multiview_unet import MultiViewAttention, MultiViewUNet, MultiViewUNetConfig
from encoders.diffuview.observation import DiffuViewObservationEncoder
from encoders.diffuview.pretraining import (
    MultiViewDiffusion,
    MultiViewDiffusionLoss,
    evaluate_cross_view,
    images_to_float,
    psnr,
)
from encoders.diffuview.qformer import FiLMQFormer, sincos_2d
from encoders.diffuview.synthetic import synthetic_multiview_batch
from encoders.diffuview.text import (
    HashTextEncoder,
    MiniLMTextEncoder,
    TextEncoder,
    make_text_encoder,
)
from encoders.diffuview.unet_encoder import DiffuViewUNetEncoder

__all__ = [
    "DiffuViewObservationEncoder",
    "DiffuViewUNetEncoder",
    "DiffusersVAELatent",
    "FiLMQFormer",
    "GeometryConditioner",
    "HashTextEncoder",
    "LatentCodec",
    "MiniLMTextEncoder",
    "MultiViewAttention",
    "MultiViewDiffusion",
    "MultiViewDiffusionLoss",
    "MultiViewUNet",
    "MultiViewUNetConfig",
    "PixelLatent",
    "TextEncoder",
    "TinyAutoencoder",
    "evaluate_cross_view",
    "images_to_float",
    "make_text_encoder",
    "plucker_rays",
    "project_depth_to_camera",
    "psnr",
    "relative_poses",
    "scale_intrinsics",
    "sincos_2d",
    "splat_points",
    "synthetic_multiview_batch",
    "train_autoencoder",
    "warp_rgbd",
    "warp_sources",
]
