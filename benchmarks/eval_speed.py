"""Evaluation speed of a trained run: episodes/s with and without ending episodes at success, and with 1 vs 2
env workers, as ratios measured in the same run (variants interleaved, so a busy machine slows all alike).

    python benchmarks/eval_speed.py runs/dp4/adroit_hammer/seed0 [--episodes 4] [--reps 1] [--seed 300000]

Variants (same policy, same episode seeds):

* ``full``: every episode runs ``max_steps`` steps (``eval.end_at_success False``), one env: the reference.
* ``stop``: episodes end at their first success (the default): a solved episode costs its steps to success.
* ``stop_2w``: as ``stop`` with ``n_envs 2`` in ``ParallelEnv`` worker processes (one per core).

Printed: seconds per episode, episodes/s relative to ``full``, and the success rate of each variant (``stop`` and
``stop_2w`` must agree with each other on the per-episode outcomes up to the policy's sampling noise).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("MUJOCO_GL", "egl")  # headless: before anything imports mujoco (the restore may, before envs)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a trained run dir")
    ap.add_argument("--episodes", type=int, default=4, help="episodes per variant and repetition (even)")
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--seed", type=int, default=300_000, help="first episode seed (off the reported range)")
    args = ap.parse_args(argv)

    import torch

    from agents.evaluation import Evaluator
    from agents.receding_horizon import RecedingHorizonPolicy
    from agents.restore import restore_policy

    torch.set_num_threads(1)
    policy, cfg, env_factory = restore_policy(args.run)
    base = dataclasses.replace(cfg.eval, episodes=args.episodes, seed=args.seed, save_video=False, n_envs=1,
                               parallel=False)
    variants = {
        "full": dataclasses.replace(base, end_at_success=False),
        "stop": dataclasses.replace(base, end_at_success=True),
        "stop_2w": dataclasses.replace(base, end_at_success=True, n_envs=2, parallel=True),
    }
    evaluators = {name: Evaluator(env_factory, c, policy_factory=RecedingHorizonPolicy.from_policy)
                  for name, c in variants.items()}
    times: dict[str, list[float]] = {name: [] for name in variants}
    success: dict[str, list[float]] = {name: [] for name in variants}
    try:
        for name, ev in evaluators.items():  # warm up: build the envs (and workers) outside the timing
            _ = ev.env
        for _rep in range(args.reps):
            for name, ev in evaluators.items():
                start = time.perf_counter()
                result = ev(policy)
                times[name].append((time.perf_counter() - start) / args.episodes)
                success[name].append(result["success_rate"])
    finally:
        for ev in evaluators.values():
            ev.close()
    ref = statistics.median(times["full"])
    print(f"eval speed, {cfg.agent} {cfg.task}, {args.episodes} episodes x {args.reps} rep(s), seeds from "
          f"{args.seed}:")
    print("| variant | s / episode | episodes/s vs full | success (%) |")
    print("|---|---|---|---|")
    out = {}
    for name in variants:
        t = statistics.median(times[name])
        out[name] = {"s_per_episode": t, "ratio": ref / t, "success": statistics.mean(success[name])}
        print(f"| {name} | {t:.2f} | {ref / t:.2f}x | {100 * out[name]['success']:.0f} |")
    return out


if __name__ == "__main__":
    main()
