"""Where a real training step goes, per run: batch sampling, loss forward, backward and AdamW, on the run's own demos.

``benchmarks/dp4_step.py`` times DP4 against DP3 on one synthetic batch; this one rebuilds each given run's agent
(``agents.restore.restore_training``: its config, its demos from the cache, its loss with every auxiliary at full
weight) at its initialisation and times the four parts of a step on the run's own training windows, interleaved
between the runs, medians of process-CPU time (the steadier clock on a shared machine). Ratios are against the
first run dir, measured in the same process.

    python benchmarks/run_step_split.py runs/dp3/adroit_door/seed0 runs/dp4/adroit_door/seed0 [--steps 12]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch

PARTS = ("sample", "forward", "backward", "adamw")


class _RunStep:
    """One run's agent, window sampler and AdamW; ``time_step()`` -> seconds per part of one training step."""

    def __init__(self, run_dir: str, batch_size: int, seed: int):
        from agents.restore import restore_training, window_sampler

        restored = restore_training(run_dir, initial=True)
        self.loss = restored.parts.loss
        if hasattr(self.loss, "set_step"):
            self.loss.set_step(10**9)  # every auxiliary on (past warm-ups, the 4D loss included)
        self.sampler = window_sampler(restored.parts, restored.demos, batch_size, seed)
        self.optimizer = torch.optim.AdamW([p for p in self.loss.parameters() if p.requires_grad], lr=1e-4)
        self.generator = torch.Generator().manual_seed(seed)
        self.batch_size = batch_size

    def time_step(self) -> dict[str, float]:
        clock = [time.process_time()]
        batch = self.sampler.batch(torch.randint(self.sampler.num_windows, (self.batch_size,),
                                                 generator=self.generator))
        clock.append(time.process_time())
        out = self.loss(batch)
        total = sum(out[k] for k in out.keys() if isinstance(k, str) and k.startswith("loss_"))  # noqa: SIM118
        clock.append(time.process_time())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        clock.append(time.process_time())
        self.optimizer.step()
        clock.append(time.process_time())
        return {part: clock[i + 1] - clock[i] for i, part in enumerate(PARTS)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", help="the first one is the reference of the ratios")
    ap.add_argument("--steps", type=int, default=12, help="timed steps per run (after 3 warm-up steps)")
    ap.add_argument("--batch_size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    runs = [_RunStep(r, args.batch_size, args.seed) for r in args.run_dirs]
    times: list[dict[str, list[float]]] = [{p: [] for p in PARTS} for _ in runs]
    for step in range(args.steps + 3):
        for run, record in zip(runs, times):
            parts = run.time_step()
            if step >= 3:
                for p in PARTS:
                    record[p].append(parts[p])
    medians = [{p: statistics.median(r[p]) * 1000 for p in PARTS} for r in times]
    ref = sum(medians[0].values())
    print(f"batch {args.batch_size}, {args.threads} thread(s), medians of {args.steps} interleaved steps, "
          "process-CPU ms")
    print("| run | " + " | ".join(PARTS) + " | step | step / first |")
    print("|---|" + "---|" * (len(PARTS) + 2))
    for run_dir, m in zip(args.run_dirs, medians):
        step = sum(m.values())
        print(f"| {run_dir} | " + " | ".join(f"{m[p]:.1f}" for p in PARTS) + f" | {step:.1f} | {step / ref:.2f} |")
    return {r: m for r, m in zip(args.run_dirs, medians)}


if __name__ == "__main__":
    main()
