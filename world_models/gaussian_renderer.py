"""Differentiable 3D Gaussian splatting: a pure-torch "packed" rasterizer (CPU or GPU) and a gsplat path (CUDA).

``render_gaussians(gaussians, intrinsics, extrinsics, height, width, background)`` renders each scene ``b`` of a
:class:`~world_models.gaussians.Gaussians` batch into its ``V`` cameras and returns

* ``rgb``   ``[B, (V), H, W, 3]``: ``sum_i w_i c_i + (1 - alpha) * background``;
* ``depth`` ``[B, (V), H, W]``: **expected** z-depth, *normalised by alpha*: ``sum_i w_i z_i / max(alpha, 1e-10)``
  (gsplat's ``"ED"``); pixels nothing covers are ``0`` (the project's invalid-depth value);
* ``depth_accumulated`` ``[B, (V), H, W]``: the un-normalised ``sum_i w_i z_i`` (gsplat's ``"D"``);
* ``alpha`` ``[B, (V), H, W]``: ``sum_i w_i`` (accumulated opacity);

with ``w_i = alpha_i prod_{j<i} (1 - alpha_j)`` over the Gaussians covering the pixel sorted front to back by
their centre's camera z. The ``V`` dimension is present iff the camera arguments have one
(``intrinsics [B, V, 3, 3]``, ``extrinsics [B, V, 4, 4]``; ``[B, 3, 3]`` / ``[B, 4, 4]`` render one view).
Cameras follow docs/CONVENTIONS.md: pixel-unit ``K``, camera-to-world OpenCV extrinsics, pixel ``(i, j)`` centred
at ``(j + .5, i + .5)``.

Torch path (the reference; used on CPU and whenever gsplat is missing):

1. EWA projection per (camera, Gaussian): camera-frame mean, 2D covariance ``J W Sigma W^T J^T + eps2d I``
   (``J`` the perspective Jacobian, with gsplat's/3DGS's clamp of ``x/z``, ``y/z`` to 1.3x the field of view),
   culled outside ``(near_plane, far_plane)``, below ``alpha_threshold`` opacity, or off-image.
2. Opacity-aware footprint: a Gaussian reaches ``alpha_threshold`` at Mahalanobis radius
   ``sqrt(2 ln(opacity / alpha_threshold))``, capped at 3.33 sigma; its pixel box is that radius times the
   marginal standard deviations (rounded up), like gsplat's tight boxes.
3. Packing: one entry per (pixel, Gaussian) pair inside the box (no dense pixels x Gaussians tensor), entries
   whose alpha falls below the threshold dropped, the rest sorted by (camera, pixel, depth).
4. Compositing: ``alpha = min(alpha_max, opacity * exp(-d^T Sigma2d^-1 d / 2))``; the transmittance in front of
   each entry is the exponential of a *segmented* exclusive cumulative sum of ``log(1 - alpha)`` computed in
   float64 (float32 would lose ~1 in ``|sum|`` over millions of entries); an entry that would push the
   transmittance to ``<= 1e-4`` ends its pixel (gsplat's early stop). Weighted colours, depths and weights go into
   the images with one ``index_add``. The per-entry part has a hand-written backward (``_CompositeEntries``;
   float64 gradcheck in tests), the projection is plain autograd: gradients reach means, quaternions, scales,
   opacities and colours; the box sizes and the drop / early-stop decisions are constants.

gsplat path (``backend="auto"`` on CUDA when ``gsplat`` imports, or ``backend="gsplat"``): calls
``gsplat.rasterization`` once per scene with ``viewmats = inverse(extrinsics)`` (world-to-camera), ``Ks``,
``render_mode="RGB+ED"``, the same ``eps2d``/planes, and composites the background here. Known differences from
the torch path: gsplat hard-codes ``alpha_max = 0.999`` (torch default 0.99, settable), bins pairs into 16x16
tiles, and older gsplat versions (< 1.5) use a 3-sigma circular radius instead of the opacity-aware box (this only
changes which far-tail pixels below the alpha threshold are visited). This path has not been run on this project's
CPU-only machines.
"""

from __future__ import annotations

import math

import torch

from common.camera_geometry import invert_pose
from world_models.gaussians import Gaussians, covariance_from_scale_rotation

ALPHA_THRESHOLD = 1.0 / 255.0
EPS2D = 0.3
MAX_SIGMA_EXTENT = 3.33
TRANSMITTANCE_MIN = 1e-4

try:  # optional CUDA rasterizer
    import gsplat as _gsplat  # noqa: F401

    HAS_GSPLAT = True
except Exception:  # ImportError, or a broken CUDA extension build
    HAS_GSPLAT = False


def _camera_batch(intrinsics: torch.Tensor, extrinsics: torch.Tensor, batch: int):
    """Bring cameras to ``[B, V, 3, 3]`` / ``[B, V, 4, 4]``; return them and whether a view dim was given."""
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must end in 3x3, got {tuple(intrinsics.shape)}")
    if extrinsics.shape[-2:] != (4, 4):
        raise ValueError(f"extrinsics must end in 4x4, got {tuple(extrinsics.shape)}")
    has_views = intrinsics.dim() == 4 or extrinsics.dim() == 4
    if intrinsics.dim() == 2:
        intrinsics = intrinsics.expand(batch, 3, 3)
    if extrinsics.dim() == 2:
        extrinsics = extrinsics.expand(batch, 4, 4)
    if intrinsics.dim() == 3:
        intrinsics = intrinsics.unsqueeze(1)
    if extrinsics.dim() == 3:
        extrinsics = extrinsics.unsqueeze(1)
    if intrinsics.dim() != 4 or extrinsics.dim() != 4:
        raise ValueError("intrinsics/extrinsics must be [B, 3, 3]/[B, 4, 4] or [B, V, 3, 3]/[B, V, 4, 4]")
    views = max(intrinsics.shape[1], extrinsics.shape[1])
    try:
        intrinsics = intrinsics.expand(batch, views, 3, 3)
        extrinsics = extrinsics.expand(batch, views, 4, 4)
    except RuntimeError as err:
        raise ValueError(
            f"camera batch {tuple(intrinsics.shape[:2])}/{tuple(extrinsics.shape[:2])} does not match "
            f"{batch} scenes"
        ) from err
    return intrinsics, extrinsics, has_views


def _background(background, batch: int, views: int, like: torch.Tensor) -> torch.Tensor:
    """Background colour broadcast to ``[B, V, 3]`` from None (black), a float, ``[3]``, ``[B, 3]`` or ``[B, V, 3]``."""
    if background is None:
        return like.new_zeros(batch, views, 3)
    bg = torch.as_tensor(background, dtype=like.dtype, device=like.device)
    if bg.dim() == 0:
        bg = bg.expand(3)
    if bg.dim() == 2 and bg.shape[0] == batch:
        bg = bg.unsqueeze(1)
    try:
        return bg.expand(batch, views, 3)
    except RuntimeError as err:
        raise ValueError(f"background of shape {tuple(bg.shape)} does not broadcast to [B={batch}, V={views}, 3]") from err


def project_gaussians(
    gaussians: Gaussians,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    height: int,
    width: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = EPS2D,
    alpha_threshold: float = ALPHA_THRESHOLD,
) -> dict[str, torch.Tensor]:
    """EWA-project every Gaussian into every camera (``intrinsics [B, V, 3, 3]``, ``extrinsics [B, V, 4, 4]``).

    Returns ``[B, V, G, ...]`` tensors: ``mean2d`` (pixels, ``(u, v)``), ``conic`` (``Sigma2d^-1`` as ``(a, b, c)``
    with ``sigma = a dx^2 / 2 + b dx dy + c dy^2 / 2``), ``cov2d`` (``(xx, xy, yy)``), ``depth`` (camera z),
    ``radius`` (int64 half-sizes ``(rx, ry)`` of the pixel box) and ``visible`` (bool).
    """
    means = gaussians.means
    w2c = invert_pose(extrinsics.to(means.dtype))
    rot, trans = w2c[..., :3, :3], w2c[..., :3, 3]
    cam = torch.einsum("bvij,bgj->bvgi", rot, means) + trans.unsqueeze(2)
    x, y, z = cam.unbind(-1)
    in_depth = (z > near_plane) & (z < far_plane)
    z_safe = torch.where(in_depth, z, torch.ones_like(z))  # keeps masked entries (and their gradients) finite

    k = intrinsics.to(means.dtype)
    fx, fy = k[..., 0, 0].unsqueeze(-1), k[..., 1, 1].unsqueeze(-1)
    cx, cy = k[..., 0, 2].unsqueeze(-1), k[..., 1, 2].unsqueeze(-1)
    u = fx * x / z_safe + cx
    v = fy * y / z_safe + cy

    # Perspective Jacobian at the mean, with the view ray clamped to 1.3x the frustum (as 3DGS/gsplat do).
    lim_x_pos = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lim_x_neg = cx / fx + 0.3 * (0.5 * width / fx)
    lim_y_pos = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lim_y_neg = cy / fy + 0.3 * (0.5 * height / fy)
    tx = z_safe * torch.minimum(torch.maximum(x / z_safe, -lim_x_neg), lim_x_pos)
    ty = z_safe * torch.minimum(torch.maximum(y / z_safe, -lim_y_neg), lim_y_pos)
    zero = torch.zeros_like(z_safe)
    jac = torch.stack(
        (fx / z_safe, zero, -fx * tx / z_safe**2, zero, fy / z_safe, -fy * ty / z_safe**2), dim=-1
    ).reshape(*z.shape, 2, 3)

    cov3d = covariance_from_scale_rotation(gaussians.scales, gaussians.quats)  # [B, G, 3, 3]
    cov_cam = rot.unsqueeze(2) @ cov3d.unsqueeze(1) @ rot.transpose(-1, -2).unsqueeze(2)  # [B, V, G, 3, 3]
    cov2d = jac @ cov_cam @ jac.transpose(-1, -2)
    sxx = cov2d[..., 0, 0] + eps2d
    sxy = cov2d[..., 0, 1]
    syy = cov2d[..., 1, 1] + eps2d
    det = (sxx * syy - sxy * sxy).clamp_min(1e-12)
    conic = torch.stack((syy / det, -sxy / det, sxx / det), dim=-1)

    with torch.no_grad():
        opacity = gaussians.opacities.unsqueeze(1).expand_as(z)
        bright = opacity >= alpha_threshold
        extent = torch.sqrt(2.0 * torch.log(opacity.clamp_min(alpha_threshold) / alpha_threshold))
        extent = extent.clamp(max=MAX_SIGMA_EXTENT)
        rx = torch.ceil(extent * sxx.detach().sqrt())
        ry = torch.ceil(extent * syy.detach().sqrt())
        ud, vd = u.detach(), v.detach()
        on_image = (ud + rx > 0) & (ud - rx < width) & (vd + ry > 0) & (vd - ry < height)
        visible = in_depth & bright & on_image & (rx > 0) & (ry > 0) & torch.isfinite(ud) & torch.isfinite(vd)
        radius = torch.stack((rx, ry), dim=-1).to(torch.int64)
    return {
        "mean2d": torch.stack((u, v), dim=-1),
        "conic": conic,
        "cov2d": torch.stack((sxx, sxy, syy), dim=-1),
        "depth": z,
        "radius": radius,
        "visible": visible,
    }


class _CompositeEntries(torch.autograd.Function):
    """Front-to-back compositing of packed (pixel, Gaussian) entries with a hand-written backward.

    Autograd over the ~30 per-entry ops allocated a gradient buffer per op and made the backward 3-4x slower than
    the forward; this keeps one pass each way. Inputs: ``attrs [10, nnz]`` per (camera, Gaussian) pair
    ``(u, v, conic a, b, c, opacity, z, r, g, b)``; per entry (sorted by pixel, front to back within a pixel)
    ``pair``, ``pixel``, pixel-centre coordinates ``px``, ``py``, and the segment bookkeeping. Output
    ``[num_pixels, 5]``: accumulated ``(w*r, w*g, w*b, w*z, w)``.
    """

    @staticmethod
    def forward(ctx, attrs, pair, pixel, px, py, segment, first_index, last_index, num_pixels, alpha_max):
        u, v, ca, cb, cc, op, z, r, g, b = (row.index_select(0, pair) for row in attrs)
        dx = px - u
        dy = py - v
        sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
        gauss = torch.exp(-sigma)
        raw = op * gauss
        alpha = raw.clamp(max=alpha_max)
        log_keep = torch.log1p(-alpha.to(torch.float64))
        exclusive = torch.cumsum(log_keep, 0) - log_keep
        log_t = exclusive - exclusive.index_select(0, first_index).index_select(0, segment)
        alive = (log_t + log_keep) > math.log(TRANSMITTANCE_MIN)
        trans = torch.exp(log_t).to(attrs.dtype)
        weight = trans * alpha * alive.to(attrs.dtype)
        out = torch.zeros(5, num_pixels, dtype=attrs.dtype, device=attrs.device)
        for k, value in enumerate((weight * r, weight * g, weight * b, weight * z, weight)):
            out[k].index_add_(0, pixel, value)  # 1-D index_add is ~2x faster than a [P, 5] one on CPU
        out = out.t()
        ctx.save_for_backward(pair, pixel, segment, last_index, dx, dy, ca, cb, cc, gauss, alpha, trans, weight,
                              alive, raw < alpha_max, z, r, g, b)
        ctx.num_pairs = attrs.shape[1]
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        (pair, pixel, segment, last_index, dx, dy, ca, cb, cc, gauss, alpha, trans, weight, alive, unclamped, z,
         r, g, b) = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        gr, gg, gb, gz, gw = (grad_out[:, k].index_select(0, pixel) for k in range(5))
        s = gr * r + gg * g + gb * b + gz * z + gw  # d loss / d weight of each entry
        # Weighted sum of the entries *behind* each entry in its pixel (a segmented suffix sum, float64).
        cum = torch.cumsum((weight * s).to(torch.float64), 0)
        behind = (cum.index_select(0, last_index).index_select(0, segment) - cum).to(alpha.dtype)
        d_alpha = (trans * s * alive.to(alpha.dtype) - behind / (1.0 - alpha)) * unclamped.to(alpha.dtype)
        d_sigma = -alpha * d_alpha
        grads = (
            -d_sigma * (ca * dx + cb * dy),  # u
            -d_sigma * (cb * dx + cc * dy),  # v
            0.5 * d_sigma * dx * dx,  # conic a
            d_sigma * dx * dy,  # conic b
            0.5 * d_sigma * dy * dy,  # conic c
            gauss * d_alpha,  # opacity
            weight * gz,  # z
            weight * gr,
            weight * gg,
            weight * gb,
        )
        grad_attrs = torch.zeros(10, ctx.num_pairs, dtype=alpha.dtype, device=alpha.device)
        for k, grad in enumerate(grads):
            grad_attrs[k].index_add_(0, pair, grad)
        return grad_attrs, None, None, None, None, None, None, None, None, None


def _packed_rasterize(
    gaussians: Gaussians,
    proj: dict[str, torch.Tensor],
    height: int,
    width: int,
    alpha_max: float,
    alpha_threshold: float,
) -> torch.Tensor:
    """Composite the projected Gaussians; returns ``[B, V, H, W, 5]`` = (w*rgb, w*z, w) accumulated per pixel."""
    b, v, g = proj["depth"].shape
    dtype, device = gaussians.means.dtype, gaussians.means.device
    num_pixels = b * v * height * width
    with torch.no_grad():
        bi, vi, gi = proj["visible"].nonzero(as_tuple=True)
        cam = bi * v + vi
        flat = cam * g + gi  # index into the [B*V*G] projection tensors
        depth = proj["depth"].detach().reshape(-1).index_select(0, flat)
        order = torch.argsort(depth, stable=True)
        order = order.index_select(0, torch.argsort(cam.index_select(0, order), stable=True))
        cam, flat = cam.index_select(0, order), flat.index_select(0, order)  # pairs sorted by (camera, depth)
        scene_gauss = bi.index_select(0, order) * g + gi.index_select(0, order)

        cu, cv = proj["mean2d"].detach().reshape(-1, 2).index_select(0, flat).unbind(-1)
        rx, ry = proj["radius"].reshape(-1, 2).index_select(0, flat).unbind(-1)
        # Pixel columns j with |j + .5 - u| <= rx, clipped to the image (rows likewise).
        j0 = torch.ceil(cu - rx - 0.5).clamp(0, width - 1).to(torch.int64)
        j1 = torch.floor(cu + rx - 0.5).clamp(-1, width - 1).to(torch.int64)
        i0 = torch.ceil(cv - ry - 0.5).clamp(0, height - 1).to(torch.int64)
        i1 = torch.floor(cv + ry - 0.5).clamp(-1, height - 1).to(torch.int64)
        box_w = (j1 - j0 + 1).clamp_min(0)
        box_h = (i1 - i0 + 1).clamp_min(0)
        # Expand pairs -> box rows -> box pixels with two repeat_interleaves (no integer division).
        row_pair = torch.repeat_interleave(torch.arange(box_h.numel(), device=device), box_h)
        row_start = (torch.cumsum(box_h, 0) - box_h).index_select(0, row_pair)
        row_of = i0.index_select(0, row_pair) + torch.arange(row_pair.numel(), device=device) - row_start
        row_w = box_w.index_select(0, row_pair)
        entry_row = torch.repeat_interleave(torch.arange(row_w.numel(), device=device), row_w)
        col_start = (torch.cumsum(row_w, 0) - row_w).index_select(0, entry_row)
        col = j0.index_select(0, row_pair).index_select(0, entry_row) + torch.arange(
            entry_row.numel(), device=device) - col_start
        row = row_of.index_select(0, entry_row)
        pair = row_pair.index_select(0, entry_row)

        # Cheap alpha to drop entries under the threshold before sorting.
        ca, cb, cc = proj["conic"].detach().reshape(-1, 3).index_select(0, flat).unbind(-1)
        opac = gaussians.opacities.detach().reshape(-1).index_select(0, scene_gauss)
        dx = col.to(dtype) + 0.5 - cu.index_select(0, pair)
        dy = row.to(dtype) + 0.5 - cv.index_select(0, pair)
        sigma = 0.5 * (ca.index_select(0, pair) * dx * dx + cc.index_select(0, pair) * dy * dy)
        sigma = sigma + cb.index_select(0, pair) * dx * dy
        keep = ((sigma >= 0) & (opac.index_select(0, pair) * torch.exp(-sigma) >= alpha_threshold))
        keep = keep.nonzero(as_tuple=True)[0]
        pixel = (cam.index_select(0, pair) * height + row) * width + col
        pixel, perm = torch.sort(pixel.index_select(0, keep), stable=True)  # (camera, pixel), then depth
        keep = keep.index_select(0, perm)
        pair = pair.index_select(0, keep)
        px = col.index_select(0, keep).to(dtype) + 0.5
        py = row.index_select(0, keep).to(dtype) + 0.5
        first = torch.ones_like(pixel, dtype=torch.bool)
        first[1:] = pixel[1:] != pixel[:-1]
        segment = torch.cumsum(first, 0) - 1
        first_index = first.nonzero(as_tuple=True)[0]
        last_index = torch.cat((first_index[1:] - 1, first_index.new_tensor([pixel.numel() - 1])))

    mean2d = proj["mean2d"].reshape(-1, 2).index_select(0, flat)
    conic = proj["conic"].reshape(-1, 3).index_select(0, flat)
    attrs = torch.cat(
        (
            mean2d.t(),
            conic.t(),
            gaussians.opacities.reshape(1, -1).index_select(1, scene_gauss),
            proj["depth"].reshape(1, -1).index_select(1, flat),
            gaussians.colors.reshape(-1, 3).index_select(0, scene_gauss).t(),
        ),
        dim=0,
    ).contiguous()  # [10, nnz]
    if pixel.numel() == 0:  # nothing visible: keep the graph (zero gradients) without calling the kernel
        return (attrs.sum() * 0).expand(b, v, height, width, 5).contiguous()
    out = _CompositeEntries.apply(attrs, pair, pixel, px, py, segment, first_index, last_index, num_pixels,
                                  alpha_max)
    return out.reshape(b, v, height, width, 5)


def _render_torch(gaussians, intrinsics, extrinsics, height, width, near_plane, far_plane, eps2d, alpha_max,
                  alpha_threshold):
    proj = project_gaussians(gaussians, intrinsics, extrinsics, height, width, near_plane, far_plane, eps2d,
                             alpha_threshold)
    acc = _packed_rasterize(gaussians, proj, height, width, alpha_max, alpha_threshold)
    return acc[..., :3], acc[..., 3], acc[..., 4]


def _render_gsplat(gaussians, intrinsics, extrinsics, height, width, near_plane, far_plane, eps2d):
    """gsplat.rasterization per scene (its viewmats are world-to-camera); returns colour, accumulated z, alpha."""
    from gsplat import rasterization

    viewmats = invert_pose(extrinsics.float())
    rgbs, depths, alphas = [], [], []
    for b in range(gaussians.batch_size):
        colors, alpha, _ = rasterization(
            means=gaussians.means[b].float().contiguous(),
            quats=gaussians.quats[b].float().contiguous(),
            scales=gaussians.scales[b].float().contiguous(),
            opacities=gaussians.opacities[b].float().contiguous(),
            colors=gaussians.colors[b].float().contiguous(),
            viewmats=viewmats[b].contiguous(),
            Ks=intrinsics[b].float().contiguous(),
            width=width,
            height=height,
            near_plane=near_plane,
            far_plane=far_plane,
            eps2d=eps2d,
            packed=True,
            render_mode="RGB+ED",
        )  # colors [V, H, W, 4] (depth last, expected = normalised by alpha), alpha [V, H, W, 1]
        alpha = alpha[..., 0]
        rgbs.append(colors[..., :3])
        depths.append(colors[..., 3] * alpha)  # back to accumulated depth; normalised below like the torch path
        alphas.append(alpha)
    dtype = gaussians.means.dtype
    return torch.stack(rgbs).to(dtype), torch.stack(depths).to(dtype), torch.stack(alphas).to(dtype)


def render_gaussians(
    gaussians: Gaussians,
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    height: int,
    width: int,
    background=None,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = EPS2D,
    alpha_max: float = 0.99,
    alpha_threshold: float = ALPHA_THRESHOLD,
    backend: str = "auto",
) -> dict[str, torch.Tensor]:
    """Render a batch of Gaussian scenes into their cameras (see the module docstring for outputs and shapes).

    Args:
        gaussians: ``B`` scenes of ``G`` Gaussians.
        intrinsics: ``[B, 3, 3]`` or ``[B, V, 3, 3]`` (a bare ``[3, 3]`` is shared by all scenes).
        extrinsics: ``[B, 4, 4]`` or ``[B, V, 4, 4]`` camera-to-world, OpenCV frame.
        height, width: image size in pixels (the intrinsics must be for this size).
        background: RGB behind the Gaussians: None (black), a float, ``[3]``, ``[B, 3]`` or ``[B, V, 3]``.
        backend: ``"auto"`` (gsplat on CUDA tensors when importable, else torch), ``"torch"`` or ``"gsplat"``.
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    if backend not in ("auto", "torch", "gsplat"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'gsplat', got {backend!r}")
    intrinsics, extrinsics, has_views = _camera_batch(intrinsics, extrinsics, gaussians.batch_size)
    use_gsplat = backend == "gsplat" or (backend == "auto" and HAS_GSPLAT and gaussians.means.is_cuda)
    if use_gsplat:
        if not HAS_GSPLAT:
            raise ImportError("backend='gsplat' needs the gsplat package (pip install gsplat, CUDA only)")
        if not gaussians.means.is_cuda:
            raise ValueError("gsplat rasterizes on CUDA only; move the Gaussians to a GPU or use backend='torch'")
        rgb, depth_acc, alpha = _render_gsplat(gaussians, intrinsics, extrinsics, height, width, near_plane,
                                               far_plane, eps2d)
    else:
        rgb, depth_acc, alpha = _render_torch(gaussians, intrinsics.to(gaussians.means.device),
                                              extrinsics.to(gaussians.means.device), height, width, near_plane,
                                              far_plane, eps2d, alpha_max, alpha_threshold)
    bg = _background(background, gaussians.batch_size, intrinsics.shape[1], rgb)
    rgb = rgb + (1.0 - alpha).unsqueeze(-1) * bg[:, :, None, None, :]
    depth = depth_acc / alpha.clamp_min(1e-10)
    out = {"rgb": rgb, "depth": depth, "depth_accumulated": depth_acc, "alpha": alpha}
    if not has_views:
        out = {key: value.squeeze(1) for key, value in out.items()}
    return out
