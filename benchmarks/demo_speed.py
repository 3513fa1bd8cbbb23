"""Demo-collection speed with 1 vs 2 worker processes, as a same-run ratio (repetitions interleaved, the order
alternating, so a busy machine slows both alike); also checks that both collected the same bytes.

    python benchmarks/demo_speed.py [--tasks adroit/hammer metaworld/reach-v3] [--demos 6] [--reps 2]

Each timing is a whole ``collect_demos(..., rebuild=True)`` call: worker start-up (spawned processes import
torch and build their env) included, since that is what a recipe waits for. The recipes' observations at a small
size (point cloud of 512 points from 84 x 84 RGB-D). Not for ``adroit/pen`` (minutes per demo).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

ENV_KWARGS = {"observations": ("agent_pos", "point_cloud"), "image_size": (84, 84), "num_points": 512}


def _collect(task: str, demos: int, workers: int, cache: str) -> tuple[float, str]:
    from envs.demos import collect_demos

    start = time.perf_counter()
    ds = collect_demos(task, demos, seed=0, env_kwargs=ENV_KWARGS, cache_dir=cache, rebuild=True, progress=False,
                       num_workers=workers)
    return time.perf_counter() - start, ds.metadata["checksum"]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["adroit/hammer", "metaworld/reach-v3"])
    ap.add_argument("--demos", type=int, default=6)
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    print(f"load average before: {os.getloadavg()}")
    results = {}
    with tempfile.TemporaryDirectory() as cache:
        for task in args.tasks:
            times: dict[int, list[float]] = {1: [], 2: []}
            checksums = set()
            for rep in range(args.reps):
                for workers in ((1, 2) if rep % 2 == 0 else (2, 1)):
                    seconds, checksum = _collect(task, args.demos, workers, os.path.join(cache, f"w{workers}"))
                    times[workers].append(seconds)
                    checksums.add(checksum)
                    print(f"  {task} rep {rep} W={workers}: {seconds:.1f} s", flush=True)
            one, two = statistics.median(times[1]), statistics.median(times[2])
            results[task] = {"w1_s": one, "w2_s": two, "speedup": one / two, "same_demos": len(checksums) == 1}
            print(f"{task}: {args.demos} demos, W=1 {one:.1f} s, W=2 {two:.1f} s -> {one / two:.2f}x "
                  f"(same demos: {len(checksums) == 1})", flush=True)
    print(f"load average after: {os.getloadavg()}")
    return results


if __name__ == "__main__":
    main()
