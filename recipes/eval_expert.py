"""Evaluate a task's privileged-state expert: success at the final step over fresh episodes.

    python recipes/eval_expert.py --task adroit/door --episodes 50 --seed 1000

Runs ``make_expert(task, env)`` through a TorchRL ``Collector`` on ``make_env(task, observations=("agent_pos",))``
(state only, no rendering) with one episode per batch, and prints ``success: XX.X%`` (``success`` at the last of
the episode's steps), the mean step of first success, and seconds per episode; for a rehearsing expert
(``envs/experts/rehearsal.py``, the pen) also which rehearsal each episode played back (0 = none kept, ran live).
"""

from __future__ import annotations

import dataclasses
import time

import torch
import tyro
from torchrl.collectors import Collector
from tqdm import tqdm

from envs import make_env
from envs.experts import make_expert


@dataclasses.dataclass
class Config:
    task: str = "adroit/door"
    """Task name, e.g. adroit/door, adroit/pen, metaworld/reach-v3."""
    episodes: int = 50
    seed: int = 1000
    """Seed of the env's episode-seed generator (same seed -> same episodes)."""


def main(cfg: Config) -> float:
    torch.set_num_threads(1)
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    env = make_env(cfg.task, observations=("agent_pos",), seed=cfg.seed)
    steps = env.task.max_episode_steps
    policy = make_expert(cfg.task, env)
    collector = Collector(
        env, policy, frames_per_batch=steps, total_frames=steps * cfg.episodes, auto_register_policy_transforms=False
    )
    finals, firsts, secs, rehearsals = [], [], [], []
    bar = tqdm(total=cfg.episodes, desc=cfg.task)
    t0 = time.perf_counter()
    for batch in collector:
        success = batch["next", "success"].reshape(-1)
        finals.append(bool(success[-1]))
        if success.any():
            firsts.append(int(success.float().argmax()))
        if ("expert", "rehearsal") in batch.keys(include_nested=True):
            rehearsals.append(int(batch["expert", "rehearsal"].reshape(-1)[0]))
        secs.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        bar.update(1)
        bar.set_postfix(success=f"{100 * sum(finals) / len(finals):.0f}%")
    bar.close()
    collector.shutdown()
    env.close()
    rate = 100.0 * sum(finals) / len(finals)
    print(f"success: {rate:.1f}% ({sum(finals)}/{len(finals)}), seeds from {cfg.seed}")
    if firsts:
        print(f"mean steps to first success: {sum(firsts) / len(firsts):.1f} (episodes reaching success: {len(firsts)})")
    print(f"seconds per episode: {sum(secs) / len(secs):.2f}")
    if rehearsals:
        counts = {k: rehearsals.count(k) for k in sorted(set(rehearsals))}
        print("rehearsal played back (0 = none kept, live): " + ", ".join(f"{k}: {n}" for k, n in counts.items()))
    return rate


if __name__ == "__main__":
    main(tyro.cli(Config))
