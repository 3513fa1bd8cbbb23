"""Train and evaluate DP3 on an Adroit task (door, hammer, pen, relocate) with demos from rl4d's experts.

    python recipes/dp3_adroit.py                          # quick preset, hammer, CPU
    python recipes/dp3_adroit.py --task door --train.seed 2
    python recipes/dp3_adroit.py --preset paper --train.device cuda
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

from agents.dp3 import DP3Config, make_dp3_agent  # noqa: E402
from agents.imitation import AgentParts, DataConfig, ImitationConfig, resolve_run, run_imitation  # noqa: E402
from agents.training import EvalConfig, TrainConfig, parse_config  # noqa: E402


@dataclass
class DP3AdroitConfig(ImitationConfig):
    agent: str = "dp3"
    task: str = "hammer"
    model: DP3Config = field(default_factory=DP3Config.quick)


def quick() -> DP3AdroitConfig:
    """CPU, the same budget as DP4's main job: small UNet, the episode clock as an input, 10 full-length demos
    (200 steps) with the expert's DART noise, 2000 steps at batch 32 on 2 threads, 20 episodes at steps 1000 and
    2000. On hammer's validation episodes DP3 read 35 / 90 % (training seed 0) and 15 / 30 % (seed 1) there."""
    return DP3AdroitConfig(
        model=DP3Config.quick(clock_key="episode_progress"),
        data=DataConfig(num_demos=10),
        train=TrainConfig(steps=2000, batch_size=32, warmup_steps=100, eval_every=1000, checkpoint_every=500,
                          num_threads=2),
        eval=EvalConfig(episodes=20, best_k=1),
    )


def paper() -> DP3AdroitConfig:
    """DP3/DP4's Adroit settings: UNet 512/1024/2048, horizon 4, To 2, Ta 3, batch 32 (3000 epochs on GPU)."""
    return DP3AdroitConfig(
        model=DP3Config.paper(),
        data=DataConfig(num_demos=10),
        train=TrainConfig(steps=180_000, batch_size=32, warmup_steps=500, eval_every=6000, checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


def build_agent(model: DP3Config, shapes, action_dim: int) -> AgentParts:
    policy, loss = make_dp3_agent(model, shapes, action_dim)
    return AgentParts(policy, loss, sampler_keys=policy.obs_encoder.obs_keys)


def main(argv=None) -> dict:
    cfg = parse_config(DP3AdroitConfig, {"quick": quick, "paper": paper}, argv, default_preset="quick")
    return run_imitation(resolve_run(cfg, suite="adroit"), build_agent, data_keys=("agent_pos", "point_cloud"))


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
