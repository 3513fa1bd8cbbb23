"""Train and evaluate DP3 (point cloud + state -> Conv1D diffusion UNet) on a MetaWorld task.

    python recipes/dp3_metaworld.py                                   # quick preset, button-press, CPU minutes
    python recipes/dp3_metaworld.py --task drawer-open-v3 --train.seed 1
    python recipes/dp3_metaworld.py --preset paper --train.device cuda --wandb.mode online
    python recipes/dp3_metaworld.py --resume                          # continue a killed run
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

from agents.dp3 import DP3Config, make_dp3_agent  # noqa: E402
from agents.imitation import AgentParts, DataConfig, ImitationConfig, resolve_run, run_imitation  # noqa: E402
from agents.training import EvalConfig, TrainConfig, parse_config  # noqa: E402


@dataclass
class DP3MetaWorldConfig(ImitationConfig):
    agent: str = "dp3"
    task: str = "button-press-v3"
    model: DP3Config = field(default_factory=DP3Config.quick)


def quick() -> DP3MetaWorldConfig:
    """CPU minutes: small UNet, 10 demos ending at success, 1500 steps at batch 64, 20 eval episodes."""
    return DP3MetaWorldConfig(
        model=DP3Config.quick(),
        data=DataConfig(num_demos=10, stop_after_success=True),
        train=TrainConfig(steps=1500, batch_size=64, lr=1e-4, warmup_steps=100, eval_every=500,
                          checkpoint_every=500, log_every=50),
        eval=EvalConfig(episodes=20, best_k=3),
    )


def paper() -> DP3MetaWorldConfig:
    """DP3's settings: UNet 512/1024/2048, horizon 4, To 2, Ta 3, batch 128 (GPU)."""
    return DP3MetaWorldConfig(
        model=DP3Config.paper(),
        data=DataConfig(num_demos=10, stop_after_success=True),
        train=TrainConfig(steps=60_000, batch_size=128, warmup_steps=500, eval_every=6000, checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


def build_agent(model: DP3Config, shapes, action_dim: int) -> AgentParts:
    policy, loss = make_dp3_agent(model, shapes, action_dim)
    return AgentParts(policy, loss, sampler_keys=policy.obs_encoder.obs_keys)


def main(argv=None) -> dict:
    cfg = parse_config(DP3MetaWorldConfig, {"quick": quick, "paper": paper}, argv, default_preset="quick")
    return run_imitation(resolve_run(cfg, suite="metaworld"), build_agent, data_keys=("agent_pos", "point_cloud"))


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
