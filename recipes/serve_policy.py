"""Drive an env with a trained policy as a robot loop would: raw camera data in, one action per tick, latency out.

    python recipes/serve_policy.py runs/dp3/adroit_hammer/seed0                    # one episode, as fast as it can
    python recipes/serve_policy.py runs/dp3/adroit_hammer/seed0 --rate_hz 10 --episodes 3 --seed 7

The env stands in for the robot: each tick it hands over what a real setup has (proprioception, a depth image in
metres, camera intrinsics and OpenCV camera-to-world extrinsics, rgb), never the simulator's point cloud, and
``agents.deploy.load_policy(...).act(obs)`` returns the action. With ``--rate_hz`` the loop waits for the next
tick; a tick whose ``act`` overran the period is counted. Printed: latency per planned chunk (the ticks where the
diffusion model ran) and per queued tick, overruns, and each episode's success.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def robot_observations(policy_keys: list[str]) -> tuple[str, ...]:
    """What the stand-in robot sends: the policy's non-cloud keys, plus raw RGB-D and the camera matrices."""
    keys = [k for k in policy_keys if k != "point_cloud"]
    if "point_cloud" in policy_keys:
        keys += ["depth", "intrinsics", "extrinsics", "pixels"]
    return tuple(dict.fromkeys(keys))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="run dir (or one of its checkpoints/step_* folders)")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--max_steps", type=int, default=None, help="ticks per episode (default: the task's length)")
    ap.add_argument("--rate_hz", type=float, default=0.0, help="control rate; 0 = as fast as possible")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode (and of the sampling noise)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from agents.deploy import load_policy

    torch.set_num_threads(1)
    policy = load_policy(args.run, device=args.device, seed=args.seed)
    env = policy.env_factory(observations=robot_observations(policy.obs_keys))
    period = 1.0 / args.rate_hz if args.rate_hz > 0 else 0.0
    chunk_ms, queued_ms, overruns, successes = [], [], 0, []
    try:
        for episode in range(args.episodes):
            env.set_seed(args.seed + episode)
            td = env.reset()
            policy.reset()
            steps = args.max_steps or policy.max_episode_steps or 200
            success = False
            for t in range(steps):
                tick = time.perf_counter()
                obs = {k: td.get(k).numpy() for k in env.observation_spec if k in td.keys()}  # noqa: SIM118
                action = policy.act(obs)
                spent = time.perf_counter() - tick
                (chunk_ms if t % policy.n_action_steps == 0 else queued_ms).append(1000 * spent)
                td = env.step(td.set("action", torch.as_tensor(action)))["next"]
                success = success or bool(td.get("success", torch.zeros(1)).any())
                if td.get("done").any():
                    break
                if period:
                    overruns += spent > period
                    time.sleep(max(0.0, period - (time.perf_counter() - tick)))
            successes.append(success)
            print(f"episode {episode} (seed {args.seed + episode}): {'success' if success else 'failure'} "
                  f"after {t + 1} ticks", flush=True)
    finally:
        env.close()
    summary = {
        "episodes": len(successes), "success_rate": float(np.mean(successes)),
        "chunk_latency_ms_median": float(np.median(chunk_ms)),
        "queued_latency_ms_median": float(np.median(queued_ms)) if queued_ms else 0.0,
        "overruns": int(overruns),
    }
    print(f"latency per planned chunk: median {summary['chunk_latency_ms_median']:.1f} ms "
          f"(max {max(chunk_ms):.1f}); per queued tick: {summary['queued_latency_ms_median']:.2f} ms; "
          f"overruns at {args.rate_hz:g} Hz: {overruns}; success {100 * summary['success_rate']:.0f} %")
    return summary


if __name__ == "__main__":
    main()
