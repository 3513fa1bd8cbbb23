"""CUDA paths: the packed renderer on the GPU equals its CPU result, and gsplat agrees with it.

Skipped on machines without CUDA (CI and this project's CPU boxes); run them on a GPU machine with
``python -m pytest tests/test_cuda_paths.py -v`` (gsplat tests also need ``pip install gsplat``). gsplat differs
from the torch path by design in a few places (16x16 tiles, its own footprint for far tails), so it is compared
on aggregate errors, with the torch path's ``alpha_max`` set to gsplat's hard-coded 0.999.
"""

import pytest
import torch

from common.camera_geometry import intrinsics_from_fovy, look_at
from world_models.gaussian_renderer import HAS_GSPLAT, render_gaussians
from world_models.gaussians import random_gaussians

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
needs_gsplat = pytest.mark.skipif(not (torch.cuda.is_available() and HAS_GSPLAT), reason="needs CUDA and gsplat")

ATTRS = ("means", "quats", "scales", "opacities", "colors")


def _scene(device, seed=0, num=400, size=48, views=2):
    """``(gaussians with grads, K [1, V, 3, 3], E [1, V, 4, 4], size)`` on ``device``, same values on any device."""
    g = random_gaussians(1, num, center=(0, 0, 0), extent=0.3, scale_range=(0.005, 0.04),
                         generator=torch.Generator().manual_seed(seed))
    for name in ATTRS:
        setattr(g, name, getattr(g, name).to(device).requires_grad_(True))
    ks = [torch.tensor(intrinsics_from_fovy(60.0, size, size)) for _ in range(views)]
    es = [torch.tensor(look_at([0.3 * v - 0.15, -1.0, 0.3], [0.0, 0.0, 0.0])) for v in range(views)]
    return g, torch.stack(ks)[None].float().to(device), torch.stack(es)[None].float().to(device), size


def _render_and_grads(g, k, e, size, **kw):
    out = render_gaussians(g, k, e, size, size, background=0.3, **kw)
    (out["rgb"].square().mean() + out["depth"].mean() + out["alpha"].mean()).backward()
    grads = {name: getattr(g, name).grad.detach().cpu() for name in ATTRS}
    return {key: value.detach().cpu() for key, value in out.items()}, grads


def _cosine(a, b):
    return torch.nn.functional.cosine_similarity(a.flatten().double(), b.flatten().double(), dim=0).item()


@cuda
def test_packed_renderer_on_cuda_matches_cpu():
    cpu_out, cpu_grads = _render_and_grads(*_scene("cpu"), backend="torch")
    gpu_out, gpu_grads = _render_and_grads(*_scene("cuda"), backend="torch")
    for key in ("rgb", "depth", "alpha"):
        assert torch.allclose(gpu_out[key], cpu_out[key], atol=1e-4), key
    for name in ATTRS:
        assert _cosine(gpu_grads[name], cpu_grads[name]) > 0.999, name


@needs_gsplat
def test_gsplat_agrees_with_the_packed_renderer():
    ref, ref_grads = _render_and_grads(*_scene("cuda"), backend="torch", alpha_max=0.999)
    out, grads = _render_and_grads(*_scene("cuda"), backend="gsplat")
    assert ref["alpha"].max() > 0.5  # the scene is visible
    for key in ("rgb", "alpha"):
        err = (out[key] - ref[key]).abs()
        assert err.mean() < 2e-3 and err.max() < 5e-2, (key, err.mean().item(), err.max().item())
    covered = ref["alpha"] > 0.5
    depth_err = (out["depth"] - ref["depth"])[covered].abs()
    assert depth_err.mean() < 2e-3, depth_err.mean().item()
    for name in ("means", "opacities", "colors"):
        assert _cosine(grads[name], ref_grads[name]) > 0.98, name


@needs_gsplat
def test_auto_backend_uses_gsplat_on_cuda_with_the_same_output_keys():
    g, k, e, size = _scene("cuda")
    auto = render_gaussians(g, k, e, size, size)
    forced = render_gaussians(g, k, e, size, size, backend="gsplat")
    assert auto.keys() == forced.keys() == {"rgb", "depth", "depth_accumulated", "alpha"}
    for key in auto:
        assert torch.equal(auto[key], forced[key]), key
