"""Which loss moves which encoder: per encoder of a trained run, the gradient norm of the policy's diffusion loss and
of its auxiliary losses (DP4's world model, ...), and their cosine, at the run's newest checkpoint and at a fresh
initialisation.

An auxiliary loss that shares the policy's encoders (DP4's Gaussian world model reads the same point MLP and voxel
CNN) pulls their features towards what it needs; this measures how hard, on the run's own training windows. Raw
(not EMA) weights, the loss's schedule set past its warm-up, ``--batches`` batches of ``--batch_size`` windows
drawn with ``--seed``; norms averaged over batches.

    python scripts/loss_gradient_share.py runs/dp4/adroit_door/seed0 [--batches 4] [--batch_size 32] [--json F]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch
from torch import nn

from agents.restore import restore_training, window_sampler

MAIN_LOSS = "loss_diffusion"


def encoder_groups(policy: nn.Module) -> dict[str, list[nn.Parameter]]:
    """``{name: parameters}`` of the observation encoder's parts: each per-key encoder, and a global encoder."""
    enc = policy.obs_encoder
    groups = {f"encoders.{k}": list(m.parameters()) for k, m in enc.encoders.items()}
    if hasattr(enc, "global_encoder"):
        groups["global_encoder"] = list(enc.global_encoder.parameters())
    return {k: v for k, v in groups.items() if v}


def _flat_grad(loss: torch.Tensor, params: list[nn.Parameter]) -> torch.Tensor:
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return torch.cat([(g if g is not None else torch.zeros_like(p)).flatten() for g, p in zip(grads, params)])


def gradient_share(parts, demos, batches: int, batch_size: int, seed: int) -> dict:
    """Per encoder group: mean gradient norms of the main and the auxiliary losses, and their mean cosine."""
    policy, loss = parts.policy, parts.loss
    loss.set_step(10**9)  # every auxiliary at its full weight (past warm-ups and ramps)
    sampler = window_sampler(parts, demos, batch_size, seed)
    groups = encoder_groups(policy)
    out = {name: {"main_norm": 0.0, "aux_norm": 0.0, "cosine": 0.0} for name in groups}
    generator = torch.Generator().manual_seed(seed)
    for _ in range(batches):
        losses = loss(sampler.batch(torch.randint(sampler.num_windows, (batch_size,), generator=generator)))
        keys = [k for k in losses.keys() if isinstance(k, str) and k.startswith("loss_")]  # noqa: SIM118 (TensorDict)
        if MAIN_LOSS not in keys or len(keys) < 2:
            raise KeyError(f"the run's loss gives {keys}: needs {MAIN_LOSS!r} and at least one auxiliary loss")
        main = losses[MAIN_LOSS]
        aux = sum(losses[k] for k in keys if k != MAIN_LOSS)
        for name, params in groups.items():
            g_main, g_aux = _flat_grad(main, params), _flat_grad(aux, params)
            out[name]["main_norm"] += float(g_main.norm()) / batches
            out[name]["aux_norm"] += float(g_aux.norm()) / batches
            out[name]["cosine"] += float(nn.functional.cosine_similarity(g_main, g_aux, dim=0)) / batches
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--batch_size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    restored = restore_training(args.run_dir)
    result = {"run_dir": args.run_dir, "checkpoint": restored.checkpoint.name}
    result["trained"] = gradient_share(restored.parts, restored.demos, args.batches, args.batch_size, args.seed)
    fresh = restore_training(args.run_dir, initial=True)
    result["init"] = gradient_share(fresh.parts, fresh.demos, args.batches, args.batch_size, args.seed)
    print(f"{args.run_dir} ({restored.checkpoint.name} vs a fresh initialisation):")
    print("| encoder | init: main / auxiliary | trained: main / auxiliary | trained: auxiliary / main | cosine |")
    print("|---|---|---|---|---|")
    for name, t in result["trained"].items():
        i = result["init"][name]
        print(f"| {name} | {i['main_norm']:.3g} / {i['aux_norm']:.3g} | {t['main_norm']:.3g} / {t['aux_norm']:.3g} "
              f"| {t['aux_norm'] / max(t['main_norm'], 1e-12):.2f} | {t['cosine']:+.3f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
