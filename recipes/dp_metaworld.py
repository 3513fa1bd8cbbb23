"""Train and evaluate the 2D Diffusion Policy baseline (ResNet-18 GroupNorm + Conv1D UNet) on a MetaWorld or
Adroit task, on the same demos, evaluation episodes and seeds as DP3 and DP4.

    python recipes/dp_metaworld.py                                  # quick preset, button-press, CPU
    python recipes/dp_metaworld.py --task adroit/hammer --data.stop_after_success False
    python recipes/dp_metaworld.py --preset paper --train.device cuda
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

from agents.dp import DPConfig, make_dp_agent  # noqa: E402
from agents.imitation import AgentParts, DataConfig, ImitationConfig, resolve_run, run_imitation  # noqa: E402
from agents.training import EvalConfig, TrainConfig, parse_config  # noqa: E402


@dataclass
class DPMetaWorldConfig(ImitationConfig):
    agent: str = "dp"
    task: str = "button-press-v3"
    model: DPConfig = field(default_factory=DPConfig.quick)


def quick() -> DPMetaWorldConfig:
    """CPU minutes: small UNet, DP3's short horizon (4/2/3) so it matches DP3's timeline, 84x84 images.

    The ResNet-18 makes a step ~6x dearer than DP3's on CPU (about 1.5 s at batch 32 on one core), so the quick
    preset gives DP about the CPU time of DP3's quick preset (600 steps at batch 32, ~15-20 min) rather than
    its step count; ``--train.steps 1500 --train.batch_size 64`` matches DP3 step for step.
    """
    return DPMetaWorldConfig(
        model=DPConfig.quick(horizon=4, n_obs_steps=2, n_action_steps=3),
        data=DataConfig(num_demos=10, stop_after_success=True),
        train=TrainConfig(steps=600, batch_size=32, warmup_steps=50, eval_every=300, checkpoint_every=300),
        eval=EvalConfig(episodes=20, best_k=3),
    )


def paper() -> DPMetaWorldConfig:
    """Diffusion Policy's CNN settings: UNet 512/1024/2048, horizon 16, To 2, Ta 8, batch 128 (GPU)."""
    return DPMetaWorldConfig(
        model=DPConfig.paper(),
        data=DataConfig(num_demos=10, stop_after_success=True),
        train=TrainConfig(steps=60_000, batch_size=128, warmup_steps=500, eval_every=6000, checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


def build_agent(model: DPConfig, shapes, action_dim: int) -> AgentParts:
    policy, loss = make_dp_agent(model, shapes, action_dim)
    return AgentParts(policy, loss, sampler_keys=policy.obs_encoder.obs_keys)


def main(argv=None) -> dict:
    cfg = parse_config(DPMetaWorldConfig, {"quick": quick, "paper": paper}, argv, default_preset="quick")
    return run_imitation(resolve_run(cfg, suite="metaworld"), build_agent, data_keys=("agent_pos", "pixels"))


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
