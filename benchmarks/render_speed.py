"""Gaussian renderer speed: packed torch rasterizer fwd+bwd vs number of Gaussians and image size (CPU, 1 thread).

Prints a table with the packed renderer's median fwd+bwd time, the number of (pixel, Gaussian) entries it
composited, and, where it fits in memory, the brute-force dense renderer (``world_models._reference``) measured in
the same run with the ratio dense / packed. The scene is random Gaussians (scales 5-30 mm) in a 0.6 m cube seen
from 1 m with a 60 degree camera, roughly the footprint of a regressed 512-2048-point workspace.

    python benchmarks/render_speed.py [--reps 5] [--gaussians 512 2000 5000 20000] [--sizes 64 96 128]
    python benchmarks/render_speed.py --device cuda   # packed torch path on the GPU vs gsplat (when it imports)

On CUDA the reference column is gsplat's rasterizer (same scene, same run) instead of the dense renderer, and the
ratio is packed / gsplat. Tests for the CUDA paths: ``tests/test_cuda_paths.py`` (skipped without a GPU).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from common.camera_geometry import intrinsics_from_fovy, look_at
from world_models._reference import render_gaussians_dense
from world_models.gaussian_renderer import HAS_GSPLAT, project_gaussians, render_gaussians
from world_models.gaussians import random_gaussians

DENSE_LIMIT = 64 * 64 * 2048  # pixels x Gaussians the dense reference may materialise


def _scene(num, size, seed=0, device="cpu"):
    g = random_gaussians(1, num, center=(0, 0, 0), extent=0.3, scale_range=(0.005, 0.03),
                         generator=torch.Generator().manual_seed(seed))
    for name in ("means", "quats", "scales", "opacities", "colors"):
        setattr(g, name, getattr(g, name).to(device).requires_grad_(True))
    k = torch.tensor(intrinsics_from_fovy(60.0, size, size))[None].to(device)
    e = torch.tensor(look_at([0.0, -1.0, 0.3], [0.0, 0.0, 0.0]))[None].to(device)
    return g, k, e


def _sync(device):
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def _time(fn, g, k, e, size, reps):
    device = g.means.device
    times = []
    for _ in range(reps + 1):  # first call warms up
        _sync(device)
        start = time.perf_counter()
        out = fn(g, k, e, size, size, background=0.5)
        (out["rgb"].mean() + out["depth"].mean()).backward()
        _sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:]) * 1e3


def _entries(g, k, e, size):
    """Number of box entries (an upper bound of the composited pairs) for the table."""
    with torch.no_grad():
        p = project_gaussians(g, k[:, None], e[:, None], size, size)
        r = p["radius"][p["visible"]]
        return int(((2 * r[:, 0] + 1) * (2 * r[:, 1] + 1)).sum())


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--gaussians", type=int, nargs="+", default=[512, 2000, 5000, 20000])
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 96, 128])
    parser.add_argument("--device", default="cpu", help="cpu, or cuda: the packed path on the GPU vs gsplat")
    args = parser.parse_args()
    torch.set_num_threads(1)
    on_gpu = torch.device(args.device).type == "cuda"
    print(f"torch {torch.__version__}, device {args.device}, threads {torch.get_num_threads()}, reps {args.reps} "
          f"(median fwd+bwd)")
    if on_gpu:
        return _main_cuda(args)
    print(f"{'gaussians':>9} {'size':>5} {'box entries':>12} {'packed ms':>10} {'dense ms':>9} {'dense/packed':>12}")
    for num in args.gaussians:
        for size in args.sizes:
            g, k, e = _scene(num, size)
            packed = _time(render_gaussians, g, k, e, size, args.reps)
            if size * size * num <= DENSE_LIMIT:
                dense = _time(render_gaussians_dense, g, k, e, size, max(1, args.reps // 2))
                dense_s, ratio_s = f"{dense:9.1f}", f"{dense / packed:11.1f}x"
            else:
                dense_s, ratio_s = f"{'-':>9}", f"{'-':>12}"
            print(f"{num:>9} {size:>5} {_entries(g, k, e, size):>12} {packed:>10.1f} {dense_s} {ratio_s}")


def _main_cuda(args):
    """Packed torch rasterizer on the GPU against gsplat's, per scene size (gsplat column empty if it is missing)."""
    def torch_path(*a, **kw):
        return render_gaussians(*a, backend="torch", **kw)

    def gsplat_path(*a, **kw):
        return render_gaussians(*a, backend="gsplat", **kw)

    print(f"gsplat: {'yes' if HAS_GSPLAT else 'not installed'}")
    print(f"{'gaussians':>9} {'size':>5} {'packed ms':>10} {'gsplat ms':>10} {'packed/gsplat':>13}")
    for num in args.gaussians:
        for size in args.sizes:
            g, k, e = _scene(num, size, device=args.device)
            packed = _time(torch_path, g, k, e, size, args.reps)
            if HAS_GSPLAT:
                fast = _time(gsplat_path, g, k, e, size, args.reps)
                fast_s, ratio_s = f"{fast:10.2f}", f"{packed / fast:12.1f}x"
            else:
                fast_s, ratio_s = f"{'-':>10}", f"{'-':>13}"
            print(f"{num:>9} {size:>5} {packed:>10.2f} {fast_s} {ratio_s}")


if __name__ == "__main__":
    main()
