"""Train and evaluate DP4 (DP3 + global voxel encoder + dynamic Gaussian world model loss) on an Adroit task.

    python recipes/dp4_adroit.py                                     # quick preset, hammer, ~30 CPU minutes
    python recipes/dp4_adroit.py --task door --model.world_model rgbd   # an ablation (none|rgb|rgbd|rgbd_dynamics)
    python recipes/dp4_adroit.py --preset paper --train.device cuda --wandb.mode online
    python recipes/dp4_adroit.py --resume                            # continue a killed run

Writes ``<run_dir>/world_model_preview.png`` after training: per row observed RGB | rendered RGB | observed depth |
rendered depth | true next RGB | predicted next RGB | true next depth | predicted next depth.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

from agents.dp4 import DP4Config, make_dp4_agent, world_model_keys  # noqa: E402
from agents.imitation import AgentParts, DataConfig, ImitationConfig, resolve_run, run_imitation  # noqa: E402
from agents.training import EvalConfig, TrainConfig, parse_config  # noqa: E402

DATA_KEYS = ("agent_pos", "point_cloud", "pixels", "depth", "intrinsics", "extrinsics")


@dataclass
class DP4AdroitConfig(ImitationConfig):
    agent: str = "dp4"
    task: str = "hammer"
    model: DP4Config = field(default_factory=DP4Config.quick)


def quick() -> DP4AdroitConfig:
    """CPU ~30 min: small UNet, 12^3 grid, 2 renders of 32 px per step, 10 demos, 1000 steps at batch 32
    (dynamics from step 150), 10 eval episodes."""
    return DP4AdroitConfig(
        model=DP4Config.quick(),
        data=DataConfig(num_demos=10),
        train=TrainConfig(steps=1000, batch_size=32, lr=1e-4, warmup_steps=100, eval_every=1000,
                          checkpoint_every=500, log_every=50),
        eval=EvalConfig(episodes=10, best_k=1),
    )


def paper() -> DP4AdroitConfig:
    """DP4's settings (GPU): DP3's UNet, batch 32, 512 points, dynamics from step 500, 3000 epochs-equivalent."""
    return DP4AdroitConfig(
        model=DP4Config.paper(),
        data=DataConfig(num_demos=10, num_points=512),
        train=TrainConfig(steps=100_000, batch_size=32, warmup_steps=500, eval_every=10_000, checkpoint_every=5000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


def world_model_preview(loss, batch, max_samples: int = 4):
    """uint8 image grid of the world model on ``batch`` (it runs the policy's encoders it was trained with)."""
    wm = loss.world_model
    was_training = wm.training
    wm.eval()
    try:
        return wm.render_preview(batch, max_samples=max_samples)
    finally:
        wm.train(was_training)


def save_preview(run_dir, policy, loss, sampler, samples: int = 4) -> None:
    """After training: ``world_model_preview.png`` over windows spread across the demos."""
    import imageio.v3 as iio

    if loss.world_model is None:
        return
    windows = torch.linspace(0, sampler.num_windows - 1, samples).round().long()
    grid = world_model_preview(loss, sampler.batch(windows), max_samples=samples)
    path = Path(run_dir) / "world_model_preview.png"
    iio.imwrite(path, grid)
    print(f"[rl4d] world-model preview: {path}")


def build_agent(model: DP4Config, shapes, action_dim: int, task_box) -> AgentParts:
    policy, loss = make_dp4_agent(model, shapes, action_dim, task_box)
    extra, next_keys = world_model_keys(model)
    keys = list(dict.fromkeys([*policy.obs_encoder.obs_keys, *extra]))
    return AgentParts(policy, loss, sampler_keys=keys, next_obs_keys=next_keys, after_training=save_preview)


def run(cfg: ImitationConfig, suite: str) -> dict:
    """Shared by the DP4 recipes: resolve the task, wire the builder to its crop box, run."""
    from envs.tasks import get_task

    cfg = resolve_run(cfg, suite=suite)
    box = get_task(cfg.task).workspace_box
    return run_imitation(cfg, functools.partial(build_agent, task_box=box), data_keys=DATA_KEYS)


def main(argv=None) -> dict:
    torch.set_num_threads(1)
    cfg = parse_config(DP4AdroitConfig, {"quick": quick, "paper": paper}, argv, default_preset="quick")
    return run(cfg, suite="adroit")


if __name__ == "__main__":
    main()
