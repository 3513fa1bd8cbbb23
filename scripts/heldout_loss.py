"""Does a run fit its demos or the task? Its diffusion loss on its own training demos vs on held-out expert demos.

A policy whose training loss is lower than another's but whose closed-loop success is lower too may be memorising
its 10 demos (e.g. a global scene feature that tells the demos apart) rather than learning what generalises. This
rebuilds each run's agent at its newest checkpoint (raw weights, ``agents.restore.restore_training``), collects
``--episodes`` fresh expert demos of the same task and settings from another demo seed (cached like any demos),
and reports the policy's diffusion loss on both sets: same noise and timesteps for every run (the torch seed is
reset before each batch), ``--batches`` batches of ``--batch_size`` windows each. The gap held-out / train is
the measure of memorisation; compare runs of the same task and demo settings.

    python scripts/heldout_loss.py runs/curves/dp3_door_seed0 runs/curves/dp4_door_seed0 [--demo_seed 7]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch

MAIN_LOSS = "loss_diffusion"


def mean_diffusion_loss(parts, demos, batches: int, batch_size: int, seed: int) -> float:
    """Mean of the main (diffusion) loss over ``batches`` batches of windows of ``demos``, noise fixed by ``seed``."""
    from agents.restore import window_sampler

    sampler = window_sampler(parts, demos, batch_size, seed, next_obs=False)
    main = parts.loss.main if hasattr(parts.loss, "main") else parts.loss
    generator = torch.Generator().manual_seed(seed)
    total = 0.0
    with torch.no_grad():
        for i in range(batches):
            windows = torch.randint(sampler.num_windows, (batch_size,), generator=generator)
            torch.manual_seed(seed + i)  # the diffusion noise and timesteps: the same draw for every run
            total += float(main(sampler.batch(windows))[MAIN_LOSS])
    return total / batches


def heldout_loss(run_dir: str, demo_seed: int, episodes: int, batches: int, batch_size: int, seed: int) -> dict:
    """``{"train": loss, "heldout": loss, "ratio": heldout / train, "checkpoint": name}`` for one run."""
    from agents.imitation import training_demos
    from agents.restore import restore_training

    restored = restore_training(run_dir)
    cfg = restored.cfg
    if cfg.data.demo_seed == demo_seed:
        raise ValueError(f"--demo_seed {demo_seed} is the run's own demo seed: pick another for held-out demos")
    held_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, demo_seed=demo_seed, num_demos=episodes))
    held = training_demos(held_cfg, restored.data_keys)
    restored.parts.policy.eval()
    train = mean_diffusion_loss(restored.parts, restored.demos, batches, batch_size, seed)
    heldout = mean_diffusion_loss(restored.parts, held, batches, batch_size, seed)
    return {"train": train, "heldout": heldout, "ratio": heldout / max(train, 1e-12),
            "checkpoint": restored.checkpoint.name}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+")
    ap.add_argument("--demo_seed", type=int, default=7, help="demo seed of the held-out demos (not the runs')")
    ap.add_argument("--episodes", type=int, default=5, help="held-out demos to collect")
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--batch_size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    out = {r: heldout_loss(r, args.demo_seed, args.episodes, args.batches, args.batch_size, args.seed)
           for r in args.run_dirs}
    print(f"diffusion loss, {args.batches} x {args.batch_size} windows, held-out demos: seed {args.demo_seed}, "
          f"{args.episodes} episodes")
    print("| run | checkpoint | train demos | held-out demos | held-out / train |")
    print("|---|---|---|---|---|")
    for run_dir, r in out.items():
        print(f"| {run_dir} | {r['checkpoint']} | {r['train']:.4f} | {r['heldout']:.4f} | {r['ratio']:.2f} |")
    return out


if __name__ == "__main__":
    main()
