"""DP3 policy speed: DDIM action-chunk latency (batch 1) and a training step (batch 32 / 128).

Adroit-hammer shapes (512x3 cloud, 24-d state, 26-d action, horizon 4, 2 obs steps). Each figure is printed next
to DP3's public implementation measured on this machine (platform-facts.md; not the same run) and as a same-run
ratio against a reference: the same model in plain eager fp32 (``fast_short_conv=False``,
``sparse_point_backward=False``) with torch's default AdamW (a per-tensor loop on CPU; ``foreach`` is no faster
there). Ours: ``fast_short_conv=True`` (padding-only conv taps dropped, short convs as matrix products, per-chunk
kernel reuse and FiLM planning; same math), ``sparse_point_backward=True`` (back-prop only through the max-pool
winners, found by a chunked no-grad pass; same gradients) and fused AdamW, as the Trainer uses.
Wall and process-CPU times are both printed: on a shared machine CPU time is the steadier one.
A training step = DiffusionLoss forward + backward + AdamW step.

    python benchmarks/policy_speed.py --configs quick paper --reps 3 --train-reps 1
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from agents.dp3 import DP3Config, make_dp3_agent

DP3_REFERENCE = {  # platform-facts.md, DP3's code, CPU 1 thread: latency ms, train b32 s, train b128 s
    "quick": {"latency_ms": 49.0, "train_b32_s": 0.40, "train_b128_s": 1.35, "name": "simple_dp3"},
    "paper": {"latency_ms": 1028.0, "train_b32_s": 7.9, "train_b128_s": 23.9, "name": "dp3"},
}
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


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, device, reps: int, scale: float = 1.0) -> tuple[float, float]:
    """Median (wall, process CPU) time of ``fn()`` over ``reps`` calls, times ``scale``. On a shared machine the
    process CPU time is the steadier figure (it excludes time spent waiting for a core)."""
    walls, cpus = [], []
    for _ in range(reps):
        sync(device)
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync(device)
        walls.append((time.perf_counter() - w0) * scale)
        cpus.append((time.process_time() - c0) * scale)
    return statistics.median(walls), statistics.median(cpus)


def latency_ms(policy, device, reps: int) -> float:
    td = batch(1, device)
    policy.eval()
    gen = torch.Generator(device=device).manual_seed(0)
    policy.predict_action(td, generator=gen)  # warm-up (and builds the tap cache)
    return timed(lambda: policy.predict_action(td, generator=gen), device, reps, scale=1e3)


def train_step_s(policy, loss, device, b: int, reps: int, fused: bool, warmup: bool) -> float:
    policy.train()
    opt = torch.optim.AdamW(loss.parameters(), lr=1e-4, fused=True) if fused else torch.optim.AdamW(
        loss.parameters(), lr=1e-4)
    td = batch(b, device)

    def step():
        out = loss(td.clone(False))
        opt.zero_grad(set_to_none=True)
        out["loss_diffusion"].backward()
        opt.step()

    if warmup:
        step()
    return timed(step, device, reps)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=["quick"], choices=["quick", "paper"])
    parser.add_argument("--reps", type=int, default=5, help="latency repetitions (median)")
    parser.add_argument("--train-reps", type=int, default=2, help="training-step repetitions (median)")
    parser.add_argument("--batches", nargs="+", type=int, default=[32, 128])
    parser.add_argument("--no-train", action="store_true", help="latency only")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"device={device} threads={args.threads} torch={torch.__version__}")
    for name in args.configs:
        make = DP3Config.quick if name == "quick" else DP3Config.paper
        torch.manual_seed(0)
        plain = make(fast_short_conv=False, sparse_point_backward=False)
        ref_policy, ref_loss = make_dp3_agent(plain, SHAPES, ACTION_DIM)
        policy, loss = make_dp3_agent(make(fast_short_conv=True, sparse_point_backward=True), SHAPES, ACTION_DIM)
        policy.load_state_dict(ref_policy.state_dict())
        ref_policy.to(device), policy.to(device)
        n_params = sum(p.numel() for p in policy.parameters()) / 1e6
        dp3 = DP3_REFERENCE[name]
        print(f"\n[{name}] {n_params:.2f}M params (DP3 '{dp3['name']}' reference)")
        (ref_ms, ref_cpu), (our_ms, our_cpu) = (latency_ms(ref_policy, device, args.reps),
                                                latency_ms(policy, device, args.reps))
        print(f"  DDIM-{policy.num_inference_steps} chunk latency b1 [wall (cpu)]: ours {our_ms:7.1f} ({our_cpu:7.1f}) ms"
              f" | plain-eager ref {ref_ms:7.1f} ({ref_cpu:7.1f}) ms = {ref_ms / our_ms:.2f}x ({ref_cpu / our_cpu:.2f}x)"
              f" | DP3 code {dp3['latency_ms']:.0f} ms = {dp3['latency_ms'] / our_ms:.2f}x "
              f"({dp3['latency_ms'] / our_cpu:.2f}x), other run")
        for b in [] if args.no_train else args.batches:
            warm = not (name == "paper" and b >= 128)  # the b32 run already warmed the paper model
            ref_s, ref_c = train_step_s(ref_policy, ref_loss, device, b, args.train_reps, fused=False, warmup=warm)
            our_s, our_c = train_step_s(policy, loss, device, b, args.train_reps, fused=True, warmup=warm)
            key = f"train_b{b}_s"
            other = (f" | DP3 code {dp3[key]:.2f} s = {dp3[key] / our_s:.2f}x ({dp3[key] / our_c:.2f}x), other run"
                     if key in dp3 else "")
            print(f"  train step b{b} [wall (cpu)]: ours {our_s:6.2f} ({our_c:6.2f}) s | plain-eager ref {ref_s:6.2f} "
                  f"({ref_c:6.2f}) s = {ref_s / our_s:.2f}x ({ref_c / our_c:.2f}x){other}")


if __name__ == "__main__":
    main()
