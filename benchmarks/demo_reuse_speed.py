"""DP4's demos built by replaying DP3's cached ones vs the expert collecting them (``envs/demo_reuse.py``), and
whether both give the same bytes in every column.

    python benchmarks/demo_reuse_speed.py [--task adroit/door] [--demos 10]

In a temporary cache: the expert collects with DP3's quick keys (the replay's source), then DP4's quick keys are
asked for in that cache (replayed) and in an empty one (the expert again). Each timing is a whole
``collect_demos`` call at the Adroit quick presets' data settings (84 x 84, 512 points, the expert's DART noise).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

DP3_KEYS = ("agent_pos", "point_cloud", "episode_progress")
DP4_KEYS = ("agent_pos", "point_cloud", "pixels", "depth", "intrinsics", "extrinsics", "episode_progress")


def _timed_collect(task: str, demos: int, observations: tuple, cache: str):
    from envs.demos import collect_demos, default_action_noise

    start = time.perf_counter()
    ds = collect_demos(task, demos, seed=0, cache_dir=cache, progress=False, action_noise=default_action_noise(task),
                       env_kwargs={"image_size": (84, 84), "num_points": 512, "observations": observations})
    return time.perf_counter() - start, ds


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="adroit/door")
    ap.add_argument("--demos", type=int, default=10)
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    print(f"load average before: {os.getloadavg()}")
    with tempfile.TemporaryDirectory() as cache:
        dp3_s, _ = _timed_collect(args.task, args.demos, DP3_KEYS, os.path.join(cache, "shared"))
        replay_s, replayed = _timed_collect(args.task, args.demos, DP4_KEYS, os.path.join(cache, "shared"))
        expert_s, collected = _timed_collect(args.task, args.demos, DP4_KEYS, os.path.join(cache, "alone"))
        keys = set(collected.data.keys(True, True))
        same = keys == set(replayed.data.keys(True, True)) and all(
            torch.equal(collected.data[k], replayed.data[k]) for k in keys)
        was_replayed = "replayed_from" in replayed.metadata
    print(f"{args.task}, {args.demos} demos: expert with DP3's keys {dp3_s:.0f} s; DP4's keys: replay {replay_s:.0f} s "
          f"(replayed: {was_replayed}), expert {expert_s:.0f} s -> {expert_s / replay_s:.2f}x (same bytes: {same})")
    print(f"load average after: {os.getloadavg()}")
    return {"dp3_expert_s": dp3_s, "replay_s": replay_s, "dp4_expert_s": expert_s, "same_bytes": same,
            "replayed": was_replayed}


if __name__ == "__main__":
    main()
