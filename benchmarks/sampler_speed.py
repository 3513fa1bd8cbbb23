"""WindowSampler vs TorchRL's SliceSampler on the same DP3-shaped demonstrations and batch.

Data: ``episodes`` x ``steps`` transitions with a 512x6 point cloud, 24-d ``agent_pos``, 26-d ``action``.
Batch: 256 windows of 16 steps. SliceSampler (in a ReplayBuffer over an in-memory ``LazyTensorStorage``, and over
``LazyMemmapStorage`` as demos are stored) returns 256x16 rows of every key; WindowSampler returns
``obs [256, 2, ...]``, ``action [256, 16, 26]``, ``next_obs [256, ...]`` (what training reads).

    python benchmarks/sampler_speed.py [--episodes 10 --steps 200 --batches 10 --device cpu]

With ``--device cuda`` both samplers deliver their batch on the GPU (SliceSampler's moved after sampling,
WindowSampler's gathered from a copy of the table on the GPU).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, SliceSampler

from envs.window_sampler import WindowSampler


def make_table(episodes: int, steps: int) -> TensorDict:
    n = episodes * (steps + 1)
    g = torch.Generator().manual_seed(0)
    episode = torch.arange(episodes).repeat_interleave(steps + 1)
    step = torch.arange(steps + 1).repeat(episodes)
    return TensorDict(
        {
            "episode": episode,
            "step": step,
            "is_terminal_obs": (step == steps).unsqueeze(-1),
            "agent_pos": torch.randn(n, 24, generator=g),
            "point_cloud": torch.randn(n, 512, 6, generator=g),
            "action": torch.rand(n, 26, generator=g) * 2 - 1,
        },
        batch_size=[n],
    )


def time_it(fn, batches: int, device: torch.device) -> float:
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    fn()  # warm-up
    sync()
    times = []
    for _ in range(batches):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--n-obs-steps", type=int, default=2)
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    table = make_table(args.episodes, args.steps)
    n = table.shape[0]

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, storage in (
            ("SliceSampler, LazyTensorStorage", LazyTensorStorage(n)),
            ("SliceSampler, LazyMemmapStorage", LazyMemmapStorage(n, scratch_dir=tmp)),
        ):
            rb = ReplayBuffer(
                storage=storage,
                sampler=SliceSampler(slice_len=args.horizon, traj_key="episode", strict_length=True),
                batch_size=args.batch * args.horizon,
            )
            rb.extend(table)
            results[name] = time_it(lambda rb=rb: rb.sample().to(device), args.batches, device)

        sampler = WindowSampler(
            table,
            n_obs_steps=args.n_obs_steps,
            horizon=args.horizon,
            keys=("agent_pos", "point_cloud"),
            batch_size=args.batch,
            seed=0,
            device=device,
        )
        results["WindowSampler, in memory"] = time_it(sampler.sample, args.batches, device)
        same_rows = WindowSampler(
            table,
            n_obs_steps=args.horizon,
            horizon=args.horizon,
            keys=("agent_pos", "point_cloud"),
            batch_size=args.batch,
            seed=0,
            device=device,
        )
        # Every key at all Tp steps, like SliceSampler: shows the gain that is not just "fetch fewer frames".
        results[f"WindowSampler, To={args.horizon} (all rows)"] = time_it(
            same_rows.sample, args.batches, device
        )
        mm = table.memmap(f"{tmp}/table")
        lazy = WindowSampler(
            mm,
            n_obs_steps=args.n_obs_steps,
            horizon=args.horizon,
            keys=("agent_pos", "point_cloud"),
            batch_size=args.batch,
            seed=0,
            in_memory=False,
            device=device,
        )
        results["WindowSampler, memory-mapped"] = time_it(lazy.sample, args.batches, device)

    print(
        f"{args.episodes} episodes x {args.steps} steps, batch {args.batch} x {args.horizon}, "
        f"To={args.n_obs_steps}, 512x6 cloud, 24-d state, 26-d action, {args.threads} thread(s), "
        f"device {device}; median of "
        f"{args.batches} batches"
    )
    reference = results["SliceSampler, LazyTensorStorage"]
    for name, seconds in results.items():
        print(
            f"  {name:34s} {seconds * 1e3:8.1f} ms/batch   speed-up vs SliceSampler (in memory): "
            f"{reference / seconds:6.1f}x"
        )
    ours = results["WindowSampler, in memory"]
    print(f"WindowSampler / SliceSampler speed ratio: {reference / ours:.1f}x (goal >= 5x)")


if __name__ == "__main__":
    main()
