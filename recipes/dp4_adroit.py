"""Train and evaluate DP4 (DP3 + global voxel encoder + dynamic Gaussian world model loss) on an Adroit task.

    python recipes/dp4_adroit.py                                     # quick preset, hammer, <= 30 min on 2 cores
    python recipes/dp4_adroit.py --task door --model.world_model rgbd   # an ablation (none|rgb|rgbd|rgbd_dynamics)
    python recipes/dp4_adroit.py --preset paper --train.device cuda --wandb.mode online
    python recipes/dp4_adroit.py --resume                            # continue a killed run

At every evaluation and after training it writes ``<run_dir>/world_model_preview.png``, a labelled figure: per
demo window observed | rendered RGB and depth, true | predicted next RGB and depth, with per-tile L1 and a depth
colour bar in metres (a copy per evaluation in ``eval/world_model_step_<step>.png``), and ``curves.png``
(training losses and success against step).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

from agents.dp4 import DATA_KEYS, DP4Config, dp4_agent_parts
from agents.imitation import DataConfig, ImitationConfig, resolve_run, run_imitation
from agents.training import EvalConfig, TrainConfig, parse_config


@dataclass
class DP4AdroitConfig(ImitationConfig):
    agent: str = "dp4"
    task: str = "hammer"
    model: DP4Config = field(default_factory=DP4Config.quick)


def quick() -> DP4AdroitConfig:
    """The main job, <= 30 min on 2 CPU cores: small UNet, 12^3 grid, 2 renders of 32 px per step, the episode
    clock as an input, 10 demos with the expert's DART noise (hammer, door: 0.05), 2000 steps at batch 32 on 2
    threads (dynamics from step 150), one evaluation of 20 episodes at the end. Sized on validation episodes
    (docs/adroit_learning.md): DP4 on hammer read 55 % at step 1000 and 80 % at step 2000 there."""
    return DP4AdroitConfig(
        model=DP4Config.quick(clock_key="episode_progress"),
        data=DataConfig(num_demos=10),
        train=TrainConfig(steps=2000, batch_size=32, lr=1e-4, warmup_steps=100, eval_every=2000,
                          checkpoint_every=500, log_every=50, num_threads=2),
        eval=EvalConfig(episodes=20, best_k=1),
    )


def paper() -> DP4AdroitConfig:
    """DP4's settings (GPU): DP3's UNet, batch 32, 512 points, dynamics from step 500, 64^3 grid, 10 demos."""
    return DP4AdroitConfig(
        model=DP4Config.paper(),
        data=DataConfig(num_demos=10, num_points=512),
        train=TrainConfig(steps=100_000, batch_size=32, warmup_steps=500, eval_every=10_000, checkpoint_every=5000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


def restore_agent(cfg, shapes, action_dim: int):
    """``agents.restore.restore_policy``'s builder: the agent of a saved run (its task's workspace box bound)."""
    from envs.tasks import get_task

    return dp4_agent_parts(cfg.model, shapes, action_dim, task_box=get_task(cfg.task).workspace_box)


def main(argv=None) -> dict:
    cfg = parse_config(DP4AdroitConfig, {"quick": quick, "paper": paper}, argv, default_preset="quick")
    cfg = resolve_run(cfg, suite="adroit")
    from envs.tasks import get_task  # the registry imports the simulators: only after --help is answered

    build_agent = functools.partial(dp4_agent_parts, task_box=get_task(cfg.task).workspace_box)
    return run_imitation(cfg, build_agent, data_keys=DATA_KEYS)


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
