"""The packed Gaussian splatting renderer: gradients, analytic footprints, depth, dense-reference agreement, batching."""

import pytest
import torch

from common.camera_geometry import intrinsics_from_fovy, look_at
from world_models._reference import render_gaussians_dense
from world_models.gaussian_renderer import EPS2D, render_gaussians
from world_models.gaussians import Gaussians, random_gaussians

torch.set_num_threads(1)


def _camera(height, width, eye=(0.0, -1.0, 0.3), target=(0.0, 0.0, 0.0), dtype=torch.float32, fovy=60.0):
    k = torch.tensor(intrinsics_from_fovy(fovy, height, width), dtype=dtype)
    e = torch.tensor(look_at(eye, target), dtype=dtype)
    return k, e


def _single_gaussian(cam_point, pose, scale, opacity, color=(1.0, 0.5, 0.25), dtype=torch.float32):
    """One isotropic Gaussian placed at a camera-frame point of the camera with camera-to-world ``pose``."""
    pose = pose.to(dtype)
    world = pose[:3, :3] @ torch.tensor(cam_point, dtype=dtype) + pose[:3, 3]
    return Gaussians(
        means=world.reshape(1, 1, 3),
        quats=torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=dtype),
        scales=torch.full((1, 1, 3), scale, dtype=dtype),
        opacities=torch.tensor([[opacity]], dtype=dtype),
        colors=torch.tensor([[color]], dtype=dtype),
    )


def test_gradcheck_float64_small_scene():
    gen = torch.Generator().manual_seed(3)
    g = random_gaussians(1, 6, center=(0, 0, 0), extent=0.15, scale_range=(0.03, 0.08), generator=gen,
                         dtype=torch.float64)
    k, e = _camera(10, 12, dtype=torch.float64)
    k, e = k[None], e[None]
    inputs = [t.clone().requires_grad_(True) for t in (g.means, g.quats, g.scales, g.opacities, g.colors)]

    def fn(means, quats, scales, opacities, colors):
        out = render_gaussians(Gaussians(means, quats, scales, opacities, colors), k, e, 10, 12, background=0.3)
        return out["rgb"], out["depth"], out["alpha"]

    assert render_gaussians(g, k, e, 10, 12)["alpha"].max() > 0.3  # the scene is actually visible
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_isotropic_gaussian_renders_analytic_footprint():
    h, w = 33, 41
    k, pose = _camera(h, w, eye=(0.3, -0.8, 0.5))
    f = k[0, 0].item()
    z, scale, opacity = 1.5, 0.02, 0.8
    # On the optical axis the perspective Jacobian is diag(f/z, f/z): the footprint is an exact isotropic
    # Gaussian of variance (f * scale / z)^2 + eps2d centred on pixel (16, 20) (odd image: centre pixel).
    g = _single_gaussian((0.0, 0.0, z), pose, scale, opacity)
    out = render_gaussians(g, k[None], pose[None], h, w)
    alpha = out["alpha"][0]
    assert tuple(alpha.shape) == (h, w)
    ci, cj = 16, 20
    peak = torch.nonzero(alpha == alpha.max())[0].tolist()
    assert peak == [ci, cj]
    assert alpha[ci, cj].item() == pytest.approx(opacity, abs=1e-6)
    s2 = (f * scale / z) ** 2 + EPS2D
    ii, jj = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    r2 = ((ii - ci) ** 2 + (jj - cj) ** 2).float()
    expected = opacity * torch.exp(-0.5 * r2 / s2)
    drawn = expected >= 1 / 255
    assert drawn.sum() > 9
    assert torch.allclose(alpha[drawn], expected[drawn], rtol=1e-5, atol=1e-7)
    assert (alpha[~drawn] == 0).all()  # skipped below the 1/255 threshold
    rgb = out["rgb"][0]
    assert torch.allclose(rgb[ci, cj], torch.tensor([1.0, 0.5, 0.25]) * opacity, atol=1e-6)


def test_depth_of_opaque_gaussian_is_camera_z():
    h, w = 24, 32
    k, pose = _camera(h, w, eye=(-0.4, -0.9, 0.6), target=(0.1, 0.0, 0.05))
    z = 0.83
    g = _single_gaussian((0.01, -0.02, z), pose, 0.05, 0.999)
    out = render_gaussians(g, k[None], pose[None], h, w)
    covered = out["alpha"][0] > 0.05
    assert covered.sum() > 20
    assert torch.allclose(out["depth"][0][covered], torch.full_like(out["depth"][0][covered], z), atol=1e-5)
    assert torch.allclose(out["depth_accumulated"][0], out["alpha"][0] * out["depth"][0], atol=1e-6)
    assert 0.95 < out["alpha"].max().item() <= 0.99 + 1e-6  # opacity 0.999 is clamped to alpha 0.99
    assert (out["depth"][0][~(out["alpha"][0] > 0)] == 0).all()  # uncovered pixels: invalid depth 0


def test_front_gaussian_occludes_back_one():
    h, w = 20, 20
    k, pose = _camera(h, w)
    front = _single_gaussian((0.0, 0.0, 0.8), pose, 0.08, 0.99, color=(1.0, 0.0, 0.0))
    back = _single_gaussian((0.0, 0.0, 1.2), pose, 0.08, 0.99, color=(0.0, 0.0, 1.0))
    both = Gaussians(*(torch.cat((getattr(back, n), getattr(front, n)), 1)
                       for n in ("means", "quats", "scales", "opacities", "colors")))
    out = render_gaussians(both, k[None], pose[None], h, w)
    centre = out["rgb"][0, h // 2, w // 2]
    assert centre[0] > 0.85 and centre[2] < 0.1 and centre[0] > 10 * centre[2]
    assert 0.8 < out["depth"][0, h // 2, w // 2].item() < 0.85  # dominated by the front Gaussian


@pytest.mark.parametrize("views", [1, 3])
def test_packed_matches_dense_reference(views):
    gen = torch.Generator().manual_seed(views)
    h, w = 28, 36
    g = random_gaussians(2, 150, center=(0, 0, 0), extent=0.3, scale_range=(0.005, 0.06), generator=gen)
    ks, es = [], []
    for i in range(views):
        k, e = _camera(h, w, eye=(0.4 * i - 0.4, -1.0, 0.3 + 0.1 * i))
        ks.append(k)
        es.append(e)
    k = torch.stack(ks).expand(2, views, 3, 3)
    e = torch.stack(es).expand(2, views, 4, 4)
    bg = torch.rand(2, views, 3, generator=gen)
    packed = render_gaussians(g, k, e, h, w, background=bg)
    dense = render_gaussians_dense(g, k, e, h, w, background=bg)
    assert packed["rgb"].shape == (2, views, h, w, 3)
    assert packed["alpha"].max() > 0.5
    for key in ("rgb", "depth", "depth_accumulated", "alpha"):
        assert torch.allclose(packed[key], dense[key], atol=1e-5), key


def test_batch_of_cameras_equals_one_at_a_time():
    gen = torch.Generator().manual_seed(7)
    h, w = 20, 26
    g = random_gaussians(2, 100, center=(0, 0, 0), extent=0.3, generator=gen)
    cams = [_camera(h, w, eye=(x, -1.0, 0.4)) for x in (-0.5, 0.0, 0.5)]
    k = torch.stack([c[0] for c in cams])[None].expand(2, 3, 3, 3)
    e = torch.stack([c[1] for c in cams])[None].expand(2, 3, 4, 4)
    together = render_gaussians(g, k, e, h, w, background=(0.2, 0.3, 0.4))
    for b in range(2):
        for v in range(3):
            single = render_gaussians(g.index_batch(slice(b, b + 1)), k[b:b + 1, v], e[b:b + 1, v], h, w,
                                      background=(0.2, 0.3, 0.4))
            for key in ("rgb", "depth", "alpha"):
                assert torch.allclose(together[key][b, v], single[key][0], atol=1e-6), key


def test_gaussians_behind_camera_or_empty_scene_render_background():
    h, w = 12, 12
    k, pose = _camera(h, w)
    behind = _single_gaussian((0.0, 0.0, -0.5), pose, 0.1, 0.9)
    behind.means.requires_grad_(True)
    out = render_gaussians(behind, k[None], pose[None], h, w, background=0.25)
    assert torch.allclose(out["rgb"], torch.full_like(out["rgb"], 0.25))
    assert (out["alpha"] == 0).all() and (out["depth"] == 0).all()
    out["rgb"].sum().backward()
    assert behind.means.grad is not None and (behind.means.grad == 0).all()


def test_bad_inputs_raise_clear_errors():
    g = random_gaussians(1, 4)
    k, e = _camera(8, 8)
    with pytest.raises(ValueError, match="intrinsics"):
        render_gaussians(g, torch.eye(4)[None], e[None], 8, 8)
    with pytest.raises(ValueError, match="backend"):
        render_gaussians(g, k[None], e[None], 8, 8, backend="opengl")
    with pytest.raises(ValueError, match="means"):
        Gaussians(torch.zeros(4, 3), torch.zeros(4, 4), torch.ones(4, 3), torch.ones(4), torch.ones(4, 3))
    with pytest.raises(ValueError, match="opacities"):
        Gaussians(torch.zeros(1, 4, 3), torch.ones(1, 4, 4), torch.ones(1, 4, 3), torch.ones(1, 5), torch.ones(1, 4, 3))
