"""DP3 policy speed: DDIM action-chunk latency (batch 1) and the Trainer's own training step (batch 32 / 128).

Adroit-hammer shapes (512x3 cloud, 24-d state, 26-d action, horizon 4, 2 obs steps). Every figure is a same-run
ratio of ours against a reference, timed interleaved (reference, ours, reference, ours, ...) so a change in the
machine's load hits both sides alike:

- reference: the same architecture in plain eager fp32 (``fast_short_conv=False``, ``sparse_point_backward=False``),
  which times within ~5 % of DP3's public code (measured interleaved in one process when the issue was filed);
- ours: ``fast_short_conv=True`` (padding-only conv taps dropped, short convs as matrix products, per-chunk kernel
  reuse and FiLM planning; same math) and ``sparse_point_backward=True`` (back-prop only through the max-pool
  winners; same gradients).

With ``--untrimmed`` a third side is timed in the same rounds: ours with every UNet kernel tap kept (the layout
``make_unet_diffusion_policy`` built before it dropped the padding-only taps for the horizon), printed as the ratio
of that to ours: what the trim itself gives.

A training step is ``Trainer.train_step``: the loss forward, the finiteness check, backward, gradient clipping, the
trainer's AdamW (fused on CPU and CUDA, the same optimiser on both sides), the LR scheduler and the EMA update. Wall
and process-CPU times are both printed: on a shared machine CPU time is the steadier one.

    python benchmarks/policy_speed.py --configs quick paper --reps 5 --train-reps 3 [--untrimmed]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import tempfile
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from agents.dp3 import DP3Config, make_dp3_agent
from agents.training import TrainConfig, Trainer

SHAPES = {"point_cloud": (512, 3), "agent_pos": (24,)}
ACTION_DIM = 26


def batch(b: int, device: torch.device) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict({
        ("obs", "point_cloud"): torch.rand(b, 2, 512, 3, generator=g),
        ("obs", "agent_pos"): torch.randn(b, 2, 24, generator=g),
        "action": torch.rand(b, 4, ACTION_DIM, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(b, 4, dtype=torch.bool),
    }, [b]).to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def interleaved(fns: dict[str, Callable[[], object]], device: torch.device, reps: int, scale: float = 1.0
                ) -> dict[str, tuple[float, float]]:
    """Median ``(wall, process CPU)`` time of each ``fn()`` times ``scale``, over ``reps`` rounds that call every fn
    once in turn (so load changes during the run reach all of them)."""
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            _sync(device)
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            _sync(device)
            times[name].append(((time.perf_counter() - w0) * scale, (time.process_time() - c0) * scale))
    return {name: (statistics.median(t[0] for t in ts), statistics.median(t[1] for t in ts))
            for name, ts in times.items()}


def _ratio_line(label: str, unit: str, ref: tuple[float, float], ours: tuple[float, float],
                ref_name: str = "plain-eager ref") -> str:
    return (f"  {label} [wall (cpu)]: ours {ours[0]:8.2f} ({ours[1]:8.2f}) {unit} | {ref_name} {ref[0]:8.2f} "
            f"({ref[1]:8.2f}) {unit} = {ref[0] / ours[0]:.2f}x ({ref[1] / ours[1]:.2f}x)")


def untrimmed_agent(policy, ref_policy, cfg: DP3Config):
    """``(policy, loss)``: a copy of ``policy`` whose UNet keeps every kernel tap (fast path on, no ``horizon``),
    with the full-layout weights of ``ref_policy``: the same outputs, the parameter count before the trim."""
    from agents.losses.diffusion_loss import DiffusionLoss
    from agents.networks.conditional_unet1d import ConditionalUnet1D

    full = copy.deepcopy(policy)
    full.noise_net = ConditionalUnet1D(
        ACTION_DIM, policy.obs_encoder.out_dim, cfg.diffusion_step_embed_dim, cfg.down_dims, cfg.kernel_size,
        cfg.n_groups, fast_short_conv=True, blocks_per_level=cfg.blocks_per_level)
    full.noise_net.load_state_dict(ref_policy.noise_net.state_dict())
    return full, DiffusionLoss(full)


def chunk_fn(policy, device: torch.device) -> Callable[[], object]:
    """One DDIM action chunk at batch 1 (after a warm-up call that builds the per-chunk caches)."""
    td = batch(1, device)
    policy.eval()
    gen = torch.Generator(device=device).manual_seed(0)
    policy.predict_action(td, generator=gen)
    return lambda: policy.predict_action(td, generator=gen)


def train_step_fn(policy, loss, device: torch.device, b: int, run_dir: str) -> Callable[[], object]:
    """``Trainer.train_step`` on one fixed batch of ``b`` windows (after one warm-up step)."""
    cfg = TrainConfig(steps=10_000, batch_size=b, device=str(device), warmup_steps=10, progress_bar=False,
                      num_threads=torch.get_num_threads())
    trainer = Trainer(policy, loss, [], cfg, run_dir)
    td = batch(b, device)
    trainer.train_step(td.clone(False))
    return lambda: trainer.train_step(td.clone(False))


def _print_rows(label: str, unit: str, t: dict[str, tuple[float, float]]) -> None:
    print(_ratio_line(label, unit, t["ref"], t["ours"]))
    if "untrimmed" in t:
        print(_ratio_line(label, unit, t["untrimmed"], t["ours"], ref_name="ours untrimmed"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=["quick"], choices=["quick", "paper"])
    parser.add_argument("--reps", type=int, default=5, help="latency rounds (median)")
    parser.add_argument("--train-reps", type=int, default=3, help="training-step rounds (median)")
    parser.add_argument("--batches", nargs="+", type=int, default=[32, 128])
    parser.add_argument("--no-train", action="store_true", help="latency only")
    parser.add_argument("--untrimmed", action="store_true",
                        help="also time ours with every UNet kernel tap kept (what the trim gives)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"device={device} threads={args.threads} torch={torch.__version__}")
    for name in args.configs:
        make = DP3Config.quick if name == "quick" else DP3Config.paper
        torch.manual_seed(0)
        ref_policy, ref_loss = make_dp3_agent(make(fast_short_conv=False, sparse_point_backward=False), SHAPES,
                                              ACTION_DIM)
        cfg = make(fast_short_conv=True, sparse_point_backward=True)
        policy, loss = make_dp3_agent(cfg, SHAPES, ACTION_DIM)
        policy.load_state_dict(ref_policy.state_dict())
        sides = {"ref": (ref_policy, ref_loss), "ours": (policy, loss)}
        if args.untrimmed:
            sides["untrimmed"] = untrimmed_agent(policy, ref_policy, cfg)
        for side_policy, _ in sides.values():
            side_policy.to(device)
        counts = {side: sum(p.numel() for p in agent[0].parameters()) / 1e6 for side, agent in sides.items()}
        print(f"\n[{name}] {counts['ours']:.2f}M params (plain-eager ref {counts['ref']:.2f}M)")
        t = interleaved({side: chunk_fn(side_policy, device) for side, (side_policy, _) in sides.items()}, device,
                        args.reps, scale=1e3)
        label = f"DDIM-{policy.num_inference_steps} chunk latency b1"
        _print_rows(label, "ms", t)
        for b in [] if args.no_train else args.batches:
            with tempfile.TemporaryDirectory() as tmp:
                t = interleaved({side: train_step_fn(p, side_loss, device, b, f"{tmp}/{side}")
                                 for side, (p, side_loss) in sides.items()}, device, args.train_reps)
            _print_rows(f"Trainer.train_step b{b}", "s", t)


if __name__ == "__main__":
    main()
