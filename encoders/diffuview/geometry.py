"""DiffuView geometric conditioning: Plücker ray maps and z-buffered depth warping.

Convention (docs/CONVENTIONS.md): intrinsics are pixel-unit 3x3 with pixel ``(i, j)`` centred at
``(u, v) = (j + .5, i + .5)``; extrinsics are camera-to-world 4x4 in the OpenCV frame; depth is metric z-depth with
``0`` = invalid. All camera math comes from :mod:`common.camera_geometry`; this module only adds what DiffuView needs.

* **Plücker rays** (``plucker_rays``): for each pixel centre, ``d = normalize(R K^-1 [u, v, 1])`` and
  ``m = o x d`` with ``(R, o)`` the camera-to-*reference* rotation and centre. Poses are expressed relative to a
  reference camera (``T_rel = T_ref^-1 T``), so moving every camera by one rigid transform leaves the maps unchanged.
  Output ``[..., 6, H, W]`` with channels ``(dx, dy, dz, mx, my, mz)``.
* **Warping** (``warp_rgbd``): back-project a source RGB-D view, project into a target camera, keep the nearest
  point per target pixel (z-buffer by ``scatter_reduce(amin)``; not differentiable w.r.t. the geometry), mark holes.
"""

from __future__ import annotations

import torch

from common.camera_geometry import backproject_depth, camera_rays, invert_pose


def scale_intrinsics(
    intrinsics: torch.Tensor, from_hw: tuple[int, int], to_hw: tuple[int, int]
) -> torch.Tensor:
    """Intrinsics ``[..., 3, 3]`` for an image resized from ``from_hw`` to ``to_hw`` (``(H, W)``).

    With pixel-centre coordinates ``u = j + .5`` a resize maps continuous coordinates ``u' = u * W'/W`` exactly
    (pixel edges go to pixel edges), so ``fx, cx`` scale by ``W'/W`` and ``fy, cy`` by ``H'/H``.
    """
    (h0, w0), (h1, w1) = from_hw, to_hw
    if min(h0, w0, h1, w1) <= 0:
        raise ValueError(f"image sizes must be positive, got from_hw={from_hw}, to_hw={to_hw}")
    scale = torch.tensor([w1 / w0, h1 / h0, 1.0], dtype=intrinsics.dtype, device=intrinsics.device)
    return intrinsics * scale.unsqueeze(
        -1
    )  # row 0 (fx, 0, cx) by sx, row 1 (0, fy, cy) by sy, row 2 unchanged


def relative_poses(extrinsics: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Express cameras ``[..., V, 4, 4]`` (camera-to-world) in the frame of ``reference`` ``[..., 4, 4]``.

    Returns camera-to-reference poses ``T_ref^-1 @ T`` (the reference camera itself becomes the identity).
    """
    if extrinsics.shape[-2:] != (4, 4) or reference.shape[-2:] != (4, 4):
        raise ValueError(
            f"poses must be [..., 4, 4], got {tuple(extrinsics.shape)} and {tuple(reference.shape)}"
        )
    return invert_pose(reference).unsqueeze(-3) @ extrinsics


def plucker_rays(
    intrinsics: torch.Tensor,
    extrinsics: torch.Tensor,
    height: int,
    width: int,
    reference: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-pixel Plücker embedding ``[..., 6, H, W]`` = ``(d, o x d)`` with unit ``d``.

    Args:
        intrinsics: ``[..., 3, 3]`` for an image of size ``(height, width)`` (rescale with ``scale_intrinsics``
            first if the intrinsics belong to another image size).
        extrinsics: ``[..., 4, 4]`` camera-to-world (OpenCV).
        reference: optional camera-to-world ``[*batch, 4, 4]`` of the reference view, broadcast over the view
            dimension: ``extrinsics`` of ``[*batch, V, 4, 4]`` are first made relative to it. ``None`` uses the
            world frame.
    """
    if intrinsics.shape[:-2] != extrinsics.shape[:-2]:
        raise ValueError(
            f"intrinsics {tuple(intrinsics.shape)} and extrinsics {tuple(extrinsics.shape)} batch dims differ"
        )
    pose = extrinsics if reference is None else relative_poses(extrinsics, reference)
    rays = camera_rays(intrinsics, height, width)  # [..., H, W, 3], camera frame, unit z
    rot = pose[..., :3, :3]
    direction = torch.einsum("...ij,...hwj->...hwi", rot, rays)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    origin = pose[..., None, None, :3, 3].expand_as(direction)
    moment = torch.linalg.cross(origin, direction, dim=-1)
    return torch.cat([direction, moment], dim=-1).movedim(-1, -3)


def project_depth_to_camera(
    depth: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    tgt_intrinsics: torch.Tensor,
    tgt_extrinsics: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each source pixel lands in the target camera: ``uv [..., H, W, 2]`` (continuous) and z ``[..., H, W]``.

    Back-projects with ``common.camera_geometry.backproject_depth`` in the source camera frame, then applies the
    source-to-target transform ``T_t^-1 T_s`` with an einsum: ``camera_geometry.transform_points`` (and so
    ``project_points``) mis-broadcast when there are batch dims (reported to the lead), so they are not used here.
    """
    points = backproject_depth(depth, src_intrinsics)  # [..., H, W, 3] source camera frame
    src_to_tgt = invert_pose(tgt_extrinsics) @ src_extrinsics
    cam = torch.einsum("...ij,...hwj->...hwi", src_to_tgt[..., :3, :3], points)
    cam = cam + src_to_tgt[..., None, None, :3, 3]
    z = cam[..., 2]
    proj = torch.einsum("...ij,...hwj->...hwi", tgt_intrinsics, cam)
    uv = proj[..., :2] / z.clamp_min(1e-9).unsqueeze(-1)
    return uv, z


def splat_points(
    uv: torch.Tensor,
    z: torch.Tensor,
    values: torch.Tensor,
    valid: torch.Tensor,
    out_hw: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Z-buffered nearest-pixel splat of points into an image.

    Args:
        uv: ``[B, P, 2]`` continuous pixel coordinates; z: ``[B, P]`` depths; values: ``[B, P, C]``;
        valid: ``[B, P]`` bool (points to ignore are False).
    Returns:
        ``(image [B, C, H, W], depth [B, H, W], mask [B, H, W] bool)``; holes hold 0. Points that tie for the
        nearest depth of a pixel are averaged.
    """
    batch = z.shape[0]
    height, width = out_hw
    col = torch.floor(uv[..., 0])
    row = torch.floor(uv[..., 1])
    inside = valid & (z > 1e-6) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    pix = (row.clamp(0, height - 1) * width + col.clamp(0, width - 1)).long()
    flat = pix + torch.arange(batch, device=z.device).unsqueeze(-1) * (height * width)
    flat, zs, vals = flat[inside], z[inside], values[inside]
    n_pix = batch * height * width
    zbuf = torch.full((n_pix,), float("inf"), dtype=z.dtype, device=z.device)
    zbuf = zbuf.scatter_reduce(0, flat, zs, reduce="amin", include_self=True)
    winner = zs <= zbuf[flat]
    flat, zs, vals = flat[winner], zs[winner], vals[winner]
    count = torch.zeros(n_pix, dtype=z.dtype, device=z.device).index_add_(0, flat, torch.ones_like(zs))
    acc = torch.zeros(n_pix, values.shape[-1], dtype=values.dtype, device=z.device).index_add_(0, flat, vals)
    mask = count > 0
    image = acc / count.clamp_min(1).unsqueeze(-1).to(acc.dtype)
    depth_out = torch.where(mask, zbuf, torch.zeros_like(zbuf))
    image = image.view(batch, height, width, -1).permute(0, 3, 1, 2)
    return image, depth_out.view(batch, height, width), mask.view(batch, height, width)


def warp_rgbd(
    rgb: torch.Tensor,
    depth: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    tgt_intrinsics: torch.Tensor,
    tgt_extrinsics: torch.Tensor,
    out_hw: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Warp one source RGB-D view into one target camera per batch element.

    Args:
        rgb: ``[..., 3, H, W]`` (float); depth: ``[..., H, W]`` (0 = invalid).
        src_intrinsics / src_extrinsics: ``[..., 3, 3]`` / ``[..., 4, 4]`` (camera-to-world).
        tgt_intrinsics / tgt_extrinsics: same, for the target (intrinsics for an image of ``out_hw``, default
            the source size).
    Returns:
        ``(warped rgb [..., 3, Ht, Wt], warped z-depth [..., Ht, Wt], valid mask [..., Ht, Wt] bool)``.
    """
    if rgb.shape[-3] != 3 or rgb.shape[:-3] != depth.shape[:-2] or rgb.shape[-2:] != depth.shape[-2:]:
        raise ValueError(
            f"rgb must be [..., 3, H, W] matching depth [..., H, W]; got {tuple(rgb.shape)}, {tuple(depth.shape)}"
        )
    out = warp_sources(
        rgb.unsqueeze(-4),
        depth.unsqueeze(-3),
        src_intrinsics.unsqueeze(-3),
        src_extrinsics.unsqueeze(-3),
        tgt_intrinsics.unsqueeze(-3),
        tgt_extrinsics.unsqueeze(-3),
        out_hw,
    )
    return out[0].squeeze(-4), out[1].squeeze(-3), out[2].squeeze(-3)


def warp_sources(
    rgb: torch.Tensor,
    depth: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_extrinsics: torch.Tensor,
    tgt_intrinsics: torch.Tensor,
    tgt_extrinsics: torch.Tensor,
    out_hw: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fuse S source RGB-D views into each of M target cameras under one z-buffer.

    Args:
        rgb: ``[*batch, S, 3, H, W]``; depth: ``[*batch, S, H, W]``; src cameras ``[*batch, S, 3|4, 3|4]``.
        tgt_intrinsics / tgt_extrinsics: ``[*batch, M, 3, 3]`` / ``[*batch, M, 4, 4]``.
    Returns:
        ``(rgb [*batch, M, 3, Ht, Wt], depth [*batch, M, Ht, Wt], mask [*batch, M, Ht, Wt])``.
    """
    if rgb.dim() < 4 or rgb.shape[-3] != 3 or rgb.shape[:-3] != depth.shape[:-2]:
        raise ValueError(
            f"rgb must be [*batch, S, 3, H, W] matching depth [*batch, S, H, W]; got {tuple(rgb.shape)}, "
            f"{tuple(depth.shape)}"
        )
    height, width = depth.shape[-2:]
    out_hw = (height, width) if out_hw is None else tuple(out_hw)
    batch_shape = depth.shape[:-3]
    num_src, num_tgt = depth.shape[-3], tgt_extrinsics.shape[-3]
    # [*batch, M, S, ...]: every target sees every source

    def exp(x: torch.Tensor, n: int) -> torch.Tensor:  # [*batch, S, *rest(n-1 dims)] -> [*batch, M, S, *rest]
        return x.unsqueeze(-n - 1).expand(*batch_shape, num_tgt, *x.shape[len(batch_shape) :])

    tgt_k = tgt_intrinsics.unsqueeze(-3).expand(*batch_shape, num_tgt, num_src, 3, 3)
    tgt_t = tgt_extrinsics.unsqueeze(-3).expand(*batch_shape, num_tgt, num_src, 4, 4)
    uv, z = project_depth_to_camera(
        exp(depth, 3), exp(src_intrinsics, 3), exp(src_extrinsics, 3), tgt_k, tgt_t
    )
    b = batch_shape.numel() * num_tgt
    colors = exp(rgb.movedim(-3, -1), 4).reshape(b, -1, 3).to(z.dtype)
    valid = exp(depth > 0, 3).reshape(b, -1)
    image, depth_out, mask = splat_points(uv.reshape(b, -1, 2), z.reshape(b, -1), colors, valid, out_hw)
    return (
        image.reshape(*batch_shape, num_tgt, 3, *out_hw),
        depth_out.reshape(*batch_shape, num_tgt, *out_hw),
        mask.reshape(*batch_shape, num_tgt, *out_hw),
    )
