"""DiffuView's multi-view diffusion UNet: ResNet blocks + per-view 2D attention + cross-view 3D attention.

Input ``[B, V, C, h, w]``: the latents of N clean source views and M noisy target views (any N, M; V = N + M), with
the geometric conditioning already added. A binary per-view flag channel (1 = source, 0 = target) is appended
inside; it says which role a view plays, not *which* view it is. There is **no view-index or temporal positional
encoding**, so permuting the views permutes the outputs (tested), and the network works for any number of views.

* 2D spatial attention: the ``h*w`` tokens of one view attend to each other (intra-view dependencies).
* 3D full attention: the ``V*h*w`` tokens of all views of a sample attend to each other (cross-view correspondence).

Why not ``diffusers.UNet2DConditionModel``: its attention only sees one image at a time (and cross-attends to a
text sequence), so it cannot mix views. Diffusers' building blocks do fit and are reused: ``ResnetBlock2D``
(timestep-conditioned residual block), ``Downsample2D``/``Upsample2D`` and ``Timesteps``/``TimestepEmbedding``;
the attention blocks are written here because they reshape between the per-view and all-views token layouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from diffusers.models.resnet import Downsample2D, ResnetBlock2D, Upsample2D
from torch import nn


@dataclass
class MultiViewUNetConfig:
    """Widths and switches of ``MultiViewUNet``; ``quick()`` is the CPU preset (32x32 latents, 3 levels)."""

    in_channels: int = 3
    out_channels: int | None = None
    channels: tuple[int, ...] = (32, 64, 64)
    layers_per_level: int = 1
    attention_levels: tuple[bool, ...] = (False, True, True)
    num_heads: int = 4
    groups: int = 8
    use_2d_attention: bool = True
    use_3d_attention: bool = True

    @classmethod
    def quick(cls, in_channels: int = 3, **overrides) -> MultiViewUNetConfig:
        return cls(in_channels=in_channels, **overrides)


class MultiViewAttention(nn.Module):
    """Pre-norm residual self-attention over ``[B, V, C, h, w]``; ``mode='2d'`` per view, ``'3d'`` across views."""

    def __init__(self, channels: int, num_heads: int, mode: str, groups: int = 8):
        super().__init__()
        if mode not in ("2d", "3d"):
            raise ValueError(f"mode must be '2d' or '3d', got {mode!r}")
        if channels % num_heads:
            raise ValueError(f"channels ({channels}) must be divisible by num_heads ({num_heads})")
        self.mode, self.num_heads = mode, num_heads
        self.norm = nn.GroupNorm(groups, channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, v, c, h, w = x.shape
        tokens = self.norm(x.flatten(0, 1)).flatten(2).transpose(1, 2)  # [B*V, h*w, C]
        if self.mode == "3d":
            tokens = tokens.reshape(b, v * h * w, c)
        q, k, val = (
            self.qkv(tokens).unflatten(-1, (3, self.num_heads, c // self.num_heads)).permute(2, 0, 3, 1, 4)
        )
        out = F.scaled_dot_product_attention(q, k, val).transpose(1, 2).flatten(2)
        out = self.proj(out).reshape(b * v, h * w, c).transpose(1, 2).reshape(b, v, c, h, w)
        return x + out


class _ViewResBlock(nn.Module):
    """diffusers ``ResnetBlock2D`` applied to every view (views folded into the batch)."""

    def __init__(self, cin: int, cout: int, temb: int, groups: int):
        super().__init__()
        self.block = ResnetBlock2D(in_channels=cin, out_channels=cout, temb_channels=temb, groups=groups)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        b, v = x.shape[:2]
        return self.block(x.flatten(0, 1), temb.flatten(0, 1)).unflatten(0, (b, v))


class _Level(nn.Module):
    """ResNet blocks, each followed by (optional) 2D then 3D attention; records each block's output."""

    def __init__(self, cins: list[int], cout: int, temb: int, cfg: MultiViewUNetConfig, attention: bool):
        super().__init__()
        self.res = nn.ModuleList(_ViewResBlock(cin, cout, temb, cfg.groups) for cin in cins)
        self.attn = nn.ModuleList()
        for _ in cins:
            layers = []
            if attention and cfg.use_2d_attention:
                layers.append(MultiViewAttention(cout, cfg.num_heads, "2d", cfg.groups))
            if attention and cfg.use_3d_attention:
                layers.append(MultiViewAttention(cout, cfg.num_heads, "3d", cfg.groups))
            self.attn.append(nn.Sequential(*layers))


def _per_view(fn, x: torch.Tensor) -> torch.Tensor:
    b, v = x.shape[:2]
    return fn(x.flatten(0, 1)).unflatten(0, (b, v))


class MultiViewUNet(nn.Module):
    """Multi-view denoiser ``[B, V, C, h, w] -> [B, V, C_out, h, w]``; see the module docstring.

    ``forward(x, timesteps, is_source, return_features=False)``:
        x: ``[B, V, C, h, w]``; timesteps: ``[B]`` (shared by a sample's views) or ``[B, V]``;
        is_source: ``[B, V]`` bool. With ``return_features`` also returns the output of every up-sampling level,
        coarse to fine, as ``[B, V, C_i, h_i, w_i]`` tensors (the encoder's multi-scale features).
    """

    def __init__(self, config: MultiViewUNetConfig | None = None, **overrides):
        super().__init__()
        cfg = config or MultiViewUNetConfig(**overrides)
        if len(cfg.attention_levels) != len(cfg.channels):
            raise ValueError("attention_levels must have one entry per level in channels")
        self.config = cfg
        ch = list(cfg.channels)
        temb = 4 * ch[0]
        self.time_proj = Timesteps(ch[0], flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(ch[0], temb)
        self.conv_in = nn.Conv2d(cfg.in_channels + 1, ch[0], 3, 1, 1)
        n = cfg.layers_per_level
        skips = [ch[0]]
        self.down, self.downsample = nn.ModuleList(), nn.ModuleList()
        cur = ch[0]
        for lvl, c in enumerate(ch):
            self.down.append(_Level([cur] + [c] * (n - 1), c, temb, cfg, cfg.attention_levels[lvl]))
            cur = c
            skips += [c] * n
            if lvl < len(ch) - 1:
                self.downsample.append(Downsample2D(c, use_conv=True))
                skips.append(c)
        self.mid = _Level([cur, cur], cur, temb, cfg, True)
        self.up, self.upsample = nn.ModuleList(), nn.ModuleList()
        for lvl in reversed(range(len(ch))):
            c = ch[lvl]
            cins = []
            for _ in range(n + 1):
                cins.append(cur + skips.pop())
                cur = c
            self.up.append(_Level(cins, c, temb, cfg, cfg.attention_levels[lvl]))
            if lvl > 0:
                self.upsample.append(Upsample2D(c, use_conv=True))
        self.norm_out = nn.GroupNorm(cfg.groups, ch[0])
        self.conv_out = nn.Conv2d(ch[0], cfg.out_channels or cfg.in_channels, 3, 1, 1)
        self.feature_channels = [ch[lvl] for lvl in reversed(range(len(ch)))]

    def forward(
        self, x: torch.Tensor, timesteps: torch.Tensor, is_source: torch.Tensor, return_features: bool = False
    ):
        if x.dim() != 5 or x.shape[2] != self.config.in_channels:
            raise ValueError(f"x must be [B, V, {self.config.in_channels}, h, w], got {tuple(x.shape)}")
        b, v, _, h, w = x.shape
        factor = 2 ** (len(self.config.channels) - 1)
        if h % factor or w % factor:
            raise ValueError(f"latent size {(h, w)} must be divisible by {factor} (number of levels - 1)")
        if is_source.shape != (b, v):
            raise ValueError(f"is_source must be [B, V] = {(b, v)}, got {tuple(is_source.shape)}")
        t = torch.as_tensor(timesteps, device=x.device)
        t = t.reshape(b, 1).expand(b, v) if t.numel() == b and t.shape != (b, v) else t.expand(b, v)
        temb = self.time_embed(self.time_proj(t.reshape(-1)).to(x.dtype)).unflatten(0, (b, v))
        flag = is_source.to(x.dtype)[:, :, None, None, None].expand(b, v, 1, h, w)
        hidden = _per_view(self.conv_in, torch.cat([x, flag], dim=2))
        skips = [hidden]
        for lvl, level in enumerate(self.down):
            for res, attn in zip(level.res, level.attn):
                hidden = attn(res(hidden, temb))
                skips.append(hidden)
            if lvl < len(self.downsample):
                hidden = _per_view(self.downsample[lvl], hidden)
                skips.append(hidden)
        for res, attn in zip(self.mid.res, self.mid.attn):
            hidden = attn(res(hidden, temb))
        features = []
        for i, level in enumerate(self.up):
            for res, attn in zip(level.res, level.attn):
                hidden = attn(res(torch.cat([hidden, skips.pop()], dim=2), temb))
            features.append(hidden)
            if i < len(self.upsample):
                hidden = _per_view(self.upsample[i], hidden)
        out = _per_view(lambda z: self.conv_out(F.silu(self.norm_out(z))), hidden)
        return (out, features) if return_features else out
