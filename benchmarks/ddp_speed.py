"""DDP speed: train steps/s and evaluation episodes/s on 1 vs 2 processes under torchrun (gloo on CPU), as ratios
measured in the same run (the 1- and 2-process runs interleaved, so a busy machine slows both alike).

    python benchmarks/ddp_speed.py [--steps 20] [--batch 32] [--episodes 8] [--max_steps 40] [--reps 1]

* train: the quick DP3 model (UNet 128/256/384, 7.5M parameters; 256 points, 24-D state, 26-D actions) on synthetic
  batches through the real ``Trainer`` (DDP, fused AdamW, EMA); the global batch is ``--batch`` in both runs, so 2
  processes split the same work: the ratio is at most 2, less the gradient all-reduce and each rank's fixed costs.
* eval: a fixed linear policy on MetaWorld reach through the real ``Evaluator``, ``--episodes`` episodes of
  ``--max_steps`` steps (every episode runs them all), one env per process, the ranks splitting the episodes.

Each process uses one torch thread. Printed: steps/s and episodes/s per world size, the 2-vs-1 ratios and the load
average before and after (other jobs on the machine share the cores).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _train_worker(out: str, steps: int, batch: int) -> None:
    import torch
    from tensordict import TensorDict

    from agents.dp3 import DP3Config, make_dp3_agent
    from agents.training import StepSeededBatches, TrainConfig, Trainer, distributed

    torch.manual_seed(0)
    policy, loss = make_dp3_agent(DP3Config.quick(), {"point_cloud": (256, 3), "agent_pos": (24,)}, action_dim=26)
    to, tp = policy.n_obs_steps, policy.horizon

    def sample(g: torch.Generator) -> TensorDict:
        return TensorDict({("obs", "point_cloud"): torch.rand(batch, to, 256, 3, generator=g),
                           ("obs", "agent_pos"): torch.rand(batch, to, 24, generator=g),
                           "action": torch.rand(batch, tp, 26, generator=g) * 2 - 1,
                           "action_is_pad": torch.zeros(batch, tp, dtype=torch.bool)}, batch_size=[batch])

    warm = 3
    cfg = TrainConfig(steps=warm + steps, batch_size=batch, warmup_steps=1, device="cpu", progress_bar=False)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(policy, loss, StepSeededBatches(sample, seed=0), cfg, run_dir, agent="dp3")
        for _ in range(warm):
            trainer.train_step(trainer._next_batch())
        distributed.barrier()
        start = time.perf_counter()
        for _ in range(steps):
            trainer.train_step(trainer._next_batch())
        distributed.barrier()
        seconds = time.perf_counter() - start
    if distributed.is_main():
        Path(out).write_text(json.dumps({"steps_per_s": steps / seconds, "seconds": seconds}))


def _eval_worker(out: str, episodes: int, max_steps: int) -> None:
    import functools

    import torch
    from tensordict.nn import TensorDictModule

    from agents.evaluation import Evaluator
    from agents.training import EvalConfig, distributed
    from envs import make_env

    distributed.init_distributed(torch.device("cpu"))
    lin = torch.nn.Linear(4, 4)
    with torch.no_grad():
        lin.weight.copy_(torch.linspace(-1, 1, 16).reshape(4, 4))
        lin.bias.zero_()
    policy = TensorDictModule(lin, in_keys=["agent_pos"], out_keys=["action"])
    cfg = EvalConfig(episodes=episodes, n_envs=1, max_steps=max_steps, save_video=False, end_at_success=False,
                     seed=300_000)
    factory = functools.partial(make_env, "metaworld/reach-v3", observations=("agent_pos",), image_size=(32, 32))
    with Evaluator(factory, cfg) as ev:
        ev.env.reset()  # build the env before the clock starts
        distributed.barrier()
        start = time.perf_counter()
        result = ev(policy)
        seconds = time.perf_counter() - start
    if distributed.is_main():
        Path(out).write_text(json.dumps({"episodes_per_s": episodes / seconds, "seconds": seconds,
                                         "success": [e["success"] for e in result["per_episode"]]}))


def _launch(nproc: int, *worker_args: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               os.path.abspath(__file__), "--worker", *worker_args[:1], str(out), *worker_args[1:]]
        done = subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True)
        if done.returncode != 0:
            raise SystemExit(f"torchrun --nproc_per_node={nproc} failed:\n{done.stderr[-3000:]}")
        return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20, help="timed train steps per run (after 3 warm-up steps)")
    ap.add_argument("--batch", type=int, default=32, help="global batch (even)")
    ap.add_argument("--episodes", type=int, default=8, help="evaluation episodes per run (even)")
    ap.add_argument("--max_steps", type=int, default=40)
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--skip", choices=["train", "eval"], default=None)
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        import torch

        torch.set_num_threads(1)
        kind, out, *rest = args.worker
        (_train_worker if kind == "train" else _eval_worker)(out, *map(int, rest))
        return {}

    load_before = os.getloadavg()
    runs: dict[str, dict[int, list[float]]] = {"train": {1: [], 2: []}, "eval": {1: [], 2: []}}
    for _ in range(args.reps):
        for n in (1, 2):
            if args.skip != "train":
                runs["train"][n].append(_launch(n, "train", str(args.steps), str(args.batch))["steps_per_s"])
            if args.skip != "eval":
                runs["eval"][n].append(_launch(n, "eval", str(args.episodes), str(args.max_steps))["episodes_per_s"])
    load_after = os.getloadavg()
    report = {"load_before": load_before, "load_after": load_after, "cpus": os.cpu_count(), "args": vars(args)}
    print(f"{os.cpu_count()} CPUs, load average {load_before[0]:.1f} before, {load_after[0]:.1f} after")
    for what, unit in (("train", "steps/s"), ("eval", "episodes/s")):
        one, two = runs[what][1], runs[what][2]
        if not one:
            continue
        best1, best2 = max(one), max(two)
        report[what] = {"1": one, "2": two, "ratio": best2 / best1}
        print(f"{what}: 1 process {best1:.3f} {unit}, 2 processes {best2:.3f} {unit}: ratio {best2 / best1:.2f}x "
              f"(best of {len(one)})")
    return report


if __name__ == "__main__":
    main()
