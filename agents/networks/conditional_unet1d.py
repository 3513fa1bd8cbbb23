"""Conv1D UNet noise network with FiLM conditioning (Diffusion Policy / DP3).

The network denoises an action sequence ``[B, T, A]`` given a diffusion step ``[B]`` and a global conditioning
vector ``[B, C]`` (the observation encoding). Layout, as in Chi et al. 2023 and DP3:

    down:  for each width in down_dims: ResBlock, ResBlock, then a stride-2 conv (except at the last width)
    mid:   two ResBlocks at the last width
    up:    for each width in reversed(down_dims[:-1]): ResBlock(skip concat), ResBlock, transposed-conv x2
    final: Conv1dBlock, 1x1 conv back to the action dim

So the sequence is down-sampled ``len(down_dims) - 1`` times and the horizon must be a multiple of
``2 ** (len(down_dims) - 1)`` (horizon 4 works with three widths).

Speed (``fast_short_conv=True``, the default; ``False`` gives the plain reference formulation; same math either
way, checked by tests/test_unet.py):
- at DP3's horizon 4 the deepest levels run on sequences of length 1 and 2, where most taps of a size-5 "same"
  convolution only ever multiply zero padding: those taps are dropped;
- convolutions and transposed convolutions on sequences of length <= ``SHORT_LENGTH`` run as matrix products
  (im2col / col2im): PyTorch's CPU convolution takes a slow generic path for such short inputs;
- while sampling one chunk (:meth:`ConditionalUnet1D.reuse_kernels`, used by ``DiffusionPolicy.sample``) the
  trimmed kernels are built once, and :meth:`ConditionalUnet1D.plan_conditioning` computes every block's FiLM
  scale/bias for all denoising steps in one matrix product.
"""

from __future__ import annotations

import contextlib
import itertools
import math

import torch
import torch.nn.functional as F
from torch import nn


def trimmed_taps(weight: torch.Tensor, length: int) -> tuple[torch.Tensor, int]:
    """The taps of a 'same' kernel ``[C_out, C_in, k]`` that can touch real samples of a length-``length`` input.

    Returns ``(weight[:, :, half - used : half + used + 1], used)`` with ``used = min(half, length - 1)``, contiguous.
    """
    half = weight.shape[-1] // 2
    used = min(half, length - 1)
    if used == half:
        return weight, half
    return weight[:, :, half - used: half + used + 1].contiguous(), used


def fit_kernel_taps(tensor: torch.Tensor, taps: int) -> torch.Tensor:
    """A 'same' kernel (or a tensor laid out like one, e.g. its AdamW moments) ``[C_out, C_in, k]`` with its taps
    cropped or zero-padded around the centre to ``taps`` (both odd): how a kernel moves between the full layout and
    the one trimmed for a short horizon (the dropped outer taps only ever multiply zero padding)."""
    k = tensor.shape[-1]
    if k == taps:
        return tensor
    if k % 2 != 1 or taps % 2 != 1:
        raise ValueError(f"kernel taps must be odd to keep their centre, got {k} -> {taps}")
    if k > taps:  # full layout -> trimmed: keep the centre taps
        cut = (k - taps) // 2
        return tensor[..., cut: cut + taps].contiguous()
    pad = (taps - k) // 2  # trimmed -> full: the dropped taps were never used, zeros keep the same output
    return F.pad(tensor, (pad, pad))


# Sequences up to this length use the matrix-product (im2col) formulation of the 'same' convolution and of the
# up-sampling transposed convolution: PyTorch's CPU convolution takes a slow generic path for such short inputs.
SHORT_LENGTH = 8


def im2col_conv1d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: int = 1,
                  padding: int = 0) -> torch.Tensor:
    """``F.conv1d(x, weight, bias, stride, padding)`` as one matrix product over the ``[B * L_out, C_in * k]``
    patches (im2col). x ``[B, C_in, L]``, weight ``[C_out, C_in, k]``."""
    b, c, _ = x.shape
    k = weight.shape[-1]
    if k == 1 and stride == 1 and padding == 0:
        cols, length = x.transpose(1, 2), x.shape[-1]
    else:
        patches = F.pad(x, (padding, padding)).unfold(2, k, stride)  # [B, C_in, L_out, k]
        length = patches.shape[2]
        cols = patches.transpose(1, 2)
    y = F.linear(cols.reshape(b * length, c * k), weight.reshape(weight.shape[0], c * k), bias)
    return y.view(b, length, -1).transpose(1, 2)


def short_conv1d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, used: int) -> torch.Tensor:
    """Stride-1 'same' conv of ``x [B, C_in, L]`` with an (already trimmed) kernel of ``2 * used + 1`` taps.

    Taps further than ``L - 1`` from the centre multiply zero padding at every output position, so a kernel
    trimmed by :func:`trimmed_taps` gives exactly ``F.conv1d(x, full_weight, bias, padding=k // 2)``.
    """
    return im2col_conv1d(x, weight, bias, 1, used)


class ShortConv1d(nn.Conv1d):
    """Conv1d running as :func:`im2col_conv1d` on short inputs (same parameters and state_dict); used for the
    strided down-sampling and 1x1 residual convs."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, padding: int = 0,
                 fast: bool = True):
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=padding)
        self.fast = fast

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fast and x.shape[-1] <= SHORT_LENGTH:
            return im2col_conv1d(x, self.weight, self.bias, self.stride[0], self.padding[0])
        return super().forward(x)


def short_conv_transpose1d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: int,
                           padding: int) -> torch.Tensor:
    """``F.conv_transpose1d`` as a matrix product followed by an overlap-add (col2im via ``F.fold``).

    x ``[B, C_in, L]``, weight ``[C_in, C_out, k]`` -> ``[B, C_out, (L - 1) * stride - 2 * padding + k]``.
    """
    b, c, length = x.shape
    c_out, k = weight.shape[1], weight.shape[2]
    cols = x.transpose(1, 2).reshape(b * length, c) @ weight.reshape(c, c_out * k)  # [B*L, C_out*k]
    cols = cols.view(b, length, c_out * k).transpose(1, 2)  # [B, C_out*k, L]
    out_len = (length - 1) * stride - 2 * padding + k
    y = F.fold(cols, output_size=(1, out_len), kernel_size=(1, k),
               stride=(1, stride), padding=(0, padding)).view(b, c_out, out_len)
    return y if bias is None else y + bias[:, None]


class ShortConvTranspose1d(nn.ConvTranspose1d):
    """ConvTranspose1d using :func:`short_conv_transpose1d` on short inputs (same parameters and state_dict)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int, padding: int,
                 fast: bool = True):
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=padding)
        self.fast = fast

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fast and x.shape[-1] <= SHORT_LENGTH:
            return short_conv_transpose1d(x, self.weight, self.bias, self.stride[0], self.padding[0])
        return super().forward(x)


class SameConv1d(nn.Conv1d):
    """Stride-1 'same' Conv1d that skips padding-only taps on short inputs.

    With ``max_length`` (the longest sequence this layer will see, known from the policy's horizon) and ``fast``,
    the taps that can only ever multiply zero padding are not even parameters: a size-5 kernel on a length-1
    level keeps its centre tap only (at DP3's horizon 4 that drops ~65 % of the paper UNet's weights, which would
    get zero gradient yet be updated by AdamW, averaged by EMA and checkpointed). The output is the same; state
    dicts of either layout load into the other (the full layout's extra taps are sliced off on load, and a trimmed
    kernel loads into a full layer with zeros in the missing taps), so old checkpoints keep loading; the
    checkpoint loader fits their AdamW moments the same way (:meth:`adapt_saved_tensor`).

    Inside :meth:`ConditionalUnet1D.reuse_kernels` (one action chunk's denoising loop, no gradients) kernels
    trimmed further for the input length are built once and reused at every step; outside it they are sliced at
    each call, so weight updates (optimiser, EMA, ``load_state_dict``) can never meet a stale copy.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, fast: bool = True,
                 max_length: int | None = None):
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd for 'same' padding, got {kernel_size}")
        if max_length is not None and max_length < 1:
            raise ValueError(f"max_length must be >= 1, got {max_length}")
        super().__init__(in_channels, out_channels, kernel_size, padding=kernel_size // 2)
        stored = kernel_size
        if fast and max_length is not None:
            stored = 2 * min(kernel_size // 2, max_length - 1) + 1
        if stored < kernel_size:  # initialised in the full layout (same init and RNG draws), then the centre kept
            cut = (kernel_size - stored) // 2
            self.weight = nn.Parameter(self.weight.detach()[:, :, cut: cut + stored].clone())
            self.kernel_size, self.padding = (stored,), (stored // 2,)
        self.fast = fast
        self.full_kernel_size = kernel_size
        self.max_length = max_length if stored < kernel_size else None  # a limit only when taps were dropped
        self.kernel_cache: dict[int, tuple[torch.Tensor, int]] | None = None  # {length: (kernel, used)}

    def adapt_saved_tensor(self, name: str, tensor: torch.Tensor) -> torch.Tensor:
        """``tensor``, saved for parameter ``name`` (its value or a same-shaped optimiser moment) by this layer in
        the other layout (full or trimmed kernel), in this layer's layout; any other tensor is returned as it is.
        The checkpoint loader calls it for AdamW's moments; ``load_state_dict`` for the weight."""
        mine = self.weight.shape
        if (name == "weight" and tensor.ndim == 3 and tuple(tensor.shape[:2]) == tuple(mine[:2])
                and tensor.shape[-1] != mine[-1] and tensor.shape[-1] % 2 == 1):
            return fit_kernel_taps(tensor, mine[-1])
        return tensor

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "weight"
        weight = state_dict.get(key)
        if weight is not None:
            fitted = self.adapt_saved_tensor("weight", weight)
            if fitted is not weight:
                state_dict = dict(state_dict)
                state_dict[key] = fitted
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        length = x.shape[-1]
        if self.max_length is not None and length > self.max_length:
            raise ValueError(f"this conv was built for sequences of length <= {self.max_length} (its padding-only "
                             f"taps were dropped), got length {length}")
        if not self.fast or length > SHORT_LENGTH:
            return super().forward(x)
        if self.kernel_cache is None or torch.is_grad_enabled():
            weight, used = trimmed_taps(self.weight, length)
            return short_conv1d(x, weight, self.bias, used)
        hit = self.kernel_cache.get(length)
        if hit is None:
            hit = self.kernel_cache[length] = trimmed_taps(self.weight.detach(), length)
        return short_conv1d(x, hit[0], self.bias, hit[1])


class SinusoidalPosEmb(nn.Module):
    """Diffusion step ``[B]`` -> sinusoidal embedding ``[B, dim]``."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2 != 0 or dim < 4:
            raise ValueError(f"diffusion step embedding dim must be even and >= 4, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000) / (half - 1)))
        arg = t.float()[:, None] * freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, ``[B, C_in, T] -> [B, C_out, T]``."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int, fast: bool = True,
                 max_length: int | None = None):
        super().__init__(SameConv1d(c_in, c_out, kernel_size, fast, max_length), nn.GroupNorm(n_groups, c_out),
                         nn.Mish())


class ConditionalResidualBlock1D(nn.Module):
    """Two Conv1dBlocks with FiLM (per-channel scale and bias from the condition) after the first one."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int, fast: bool = True,
                 max_length: int | None = None):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups, fast, max_length)
        self.block2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups, fast, max_length)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = ShortConv1d(c_in, c_out, 1, fast=fast) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor, film: torch.Tensor | None = None) -> torch.Tensor:
        """``film``: this block's precomputed ``self.film(cond)`` ``[B, 2*C_out]`` (see ``reuse_kernels``)."""
        h = self.block1(x)
        scale, bias = (self.film(cond) if film is None else film).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Noise network ``(sample [B, T, A], timestep [B], global_cond [B, C]) -> [B, T, A]``.

    Args:
        input_dim: action dim A.
        global_cond_dim: conditioning dim C (``n_obs_steps * per-frame feature dim``).
        diffusion_step_embed_dim: sinusoidal step-embedding size (128 in DP/DP3).
        down_dims: channel widths per level, e.g. (128, 256, 384) quick / (512, 1024, 2048) paper.
        kernel_size: conv kernel (5), odd.
        n_groups: GroupNorm groups (8); must divide every width.
        blocks_per_level: residual blocks per level and in the middle: 2 (DP/DP3) or 1 (a lighter UNet).
        fast_short_conv: skip zero-padding-only taps on short sequences (same math, faster on CPU).
        horizon: the sequence length T the network will denoise; with ``fast_short_conv`` the conv taps that
            can only meet zero padding at this length are not created (fewer parameters, same output; state dicts
            of the full layout still load). None: every level keeps full kernels (any valid horizon).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 128,
        down_dims: tuple[int, ...] = (128, 256, 384),
        kernel_size: int = 5,
        n_groups: int = 8,
        fast_short_conv: bool = True,
        blocks_per_level: int = 2,
        horizon: int | None = None,
    ):
        super().__init__()
        if blocks_per_level not in (1, 2):
            raise ValueError(f"blocks_per_level must be 1 (DP3's simple UNet) or 2, got {blocks_per_level}")
        down_dims = tuple(int(d) for d in down_dims)
        if len(down_dims) < 1:
            raise ValueError("down_dims must name at least one width")
        bad = [d for d in down_dims if d % n_groups != 0]
        if bad:
            raise ValueError(f"every down_dims width must be divisible by n_groups={n_groups}; {bad} are not")
        self.input_dim = input_dim
        self.down_dims = down_dims
        self.fast_short_conv = fast_short_conv
        self._film_cat: tuple | None = None
        self._planned: tuple | None = None  # (global_cond, {timestep: per-block FiLM outputs})
        self.n_downsamples = len(down_dims) - 1
        if horizon is not None:
            self.check_horizon(horizon)
        self.horizon = horizon

        def length(level: int) -> int | None:  # sequence length at a level (0 = full horizon)
            return None if horizon is None else horizon // 2 ** level

        dsed = diffusion_step_embed_dim
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim
        k, g, f = kernel_size, n_groups, fast_short_conv
        widths = (input_dim,) + down_dims
        in_out = list(itertools.pairwise(widths))

        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(c_in, c_out, cond_dim, k, g, f, length(i)),
                ConditionalResidualBlock1D(c_out, c_out, cond_dim, k, g, f, length(i)) if blocks_per_level == 2
                else None,
                ShortConv1d(c_out, c_out, 3, stride=2, padding=1, fast=f) if not last else nn.Identity(),
            ]))
        mid = down_dims[-1]
        self.mid_modules = nn.ModuleList([
            ConditionalResidualBlock1D(mid, mid, cond_dim, k, g, f, length(self.n_downsamples))
            for _ in range(blocks_per_level)
        ])
        self.up_modules = nn.ModuleList()
        for j, (c_in, c_out) in enumerate(reversed(in_out[1:])):  # up module j runs at the level n - j
            level = self.n_downsamples - j
            self.up_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(c_out * 2, c_in, cond_dim, k, g, f, length(level)),
                ConditionalResidualBlock1D(c_in, c_in, cond_dim, k, g, f, length(level)) if blocks_per_level == 2
                else None,
                ShortConvTranspose1d(c_in, c_in, 4, stride=2, padding=1, fast=f),
            ]))
        start = down_dims[0]
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, k, g, f, length(0)), ShortConv1d(start, input_dim, 1, fast=f))

    @contextlib.contextmanager
    def reuse_kernels(self):
        """Within this block (no gradients, weights unchanged) short-sequence conv kernels are trimmed once and
        reused, e.g. across the denoising steps of one action chunk."""
        convs = [m for m in self.modules() if isinstance(m, SameConv1d)]
        for m in convs:
            m.kernel_cache = {}
        if self.fast_short_conv:
            blocks = self._res_blocks()
            with torch.no_grad():  # every block's FiLM Linear as one matrix product (they all read Mish(cond))
                self._film_cat = (torch.cat([b.film[1].weight for b in blocks]),
                                  torch.cat([b.film[1].bias for b in blocks]), [2 * b.c_out for b in blocks])
        try:
            yield self
        finally:
            for m in convs:
                m.kernel_cache = None
            self._film_cat = None
            self._planned = None

    @torch.no_grad()
    def plan_conditioning(self, timesteps: torch.Tensor, global_cond: torch.Tensor) -> None:
        """Inside :meth:`reuse_kernels`: compute every block's FiLM scale/bias for all ``timesteps`` ``[S]`` of a
        chunk at once (one matrix product), for this exact ``global_cond`` ``[B, C]``; ``forward`` calls with one of
        these timesteps and the same condition tensor then skip the step encoder and FiLM layers."""
        if self._film_cat is None:
            return
        weight, bias, sizes = self._film_cat
        steps = timesteps.to(global_cond.device).reshape(-1)
        s, b = steps.shape[0], global_cond.shape[0]
        temb = self.step_encoder(steps)  # [S, dsed]
        cond = torch.cat([temb[:, None].expand(s, b, -1), global_cond[None].expand(s, b, -1)], dim=-1)
        films = F.linear(F.mish(cond), weight, bias)  # [S, B, sum(2 * C_out)]
        self._planned = (global_cond, {int(t): films[i].split(sizes, dim=-1) for i, t in enumerate(steps.tolist())})

    def _res_blocks(self) -> list[ConditionalResidualBlock1D]:
        """Residual blocks in the order ``forward`` runs them."""
        order = [b for level in self.down_modules for b in level[:2]] + list(self.mid_modules)
        order += [b for level in self.up_modules for b in level[:2]]
        return [b for b in order if b is not None]

    def check_horizon(self, horizon: int) -> None:
        """Raise ValueError unless the UNet can down- and up-sample a sequence of this length exactly."""
        factor = 2 ** self.n_downsamples
        if horizon < 1 or horizon % factor != 0:
            raise ValueError(
                f"horizon {horizon} is not supported by a UNet with down_dims={self.down_dims}: it down-samples "
                f"{self.n_downsamples} times, so the horizon must be a positive multiple of {factor}"
            )

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor | int, global_cond: torch.Tensor) -> torch.Tensor:
        if sample.ndim != 3 or sample.shape[-1] != self.input_dim:
            raise ValueError(f"sample must be [B, T, {self.input_dim}], got {tuple(sample.shape)}")
        self.check_horizon(sample.shape[1])
        if self.horizon is not None and self.fast_short_conv and sample.shape[1] > self.horizon:
            raise ValueError(f"this UNet was built for horizon {self.horizon} (conv taps that only meet zero padding "
                             f"at that length were dropped), got a sequence of length {sample.shape[1]}")
        batch = sample.shape[0]
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], device=sample.device)
        planned = None
        if self._planned is not None and self._planned[0] is global_cond and timestep.numel() == 1:
            planned = self._planned[1].get(int(timestep))
        if planned is not None and not torch.is_grad_enabled():
            cond, films = None, iter(planned)
        else:
            timestep = timestep.to(sample.device).reshape(-1).expand(batch)
            cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
            films = iter([None] * 64)
            if self._film_cat is not None and not torch.is_grad_enabled():
                weight, bias, sizes = self._film_cat
                films = iter(F.linear(F.mish(cond), weight, bias).split(sizes, dim=1))

        x = sample.transpose(1, 2)  # [B, A, T]
        skips = []
        for res1, res2, down in self.down_modules:
            x = res1(x, cond, next(films))
            x = res2(x, cond, next(films)) if res2 is not None else x
            skips.append(x)
            x = down(x)
        for res in self.mid_modules:
            x = res(x, cond, next(films))
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = res1(x, cond, next(films))
            x = up(res2(x, cond, next(films)) if res2 is not None else x)
        return self.final_conv(x).transpose(1, 2)
