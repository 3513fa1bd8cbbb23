"""Train and evaluate DP3 (point cloud + state -> Conv1D diffusion UNet) on any task, with the suite's presets.

    python recipes/dp3.py                                          # quick preset, adroit/hammer, CPU
    python recipes/dp3.py --task maniskill/PickCube-v1 --train.seed 1
    python recipes/dp3.py --task metaworld/drawer-open-v3 --preset paper --train.device cuda
    python recipes/dp3.py --task adroit/door --resume              # continue a killed run

``recipes/dp3_adroit.py`` and ``recipes/dp3_metaworld.py`` are this recipe with the suite pinned.
"""

from __future__ import annotations

from agents.dp3 import DP3Config, DP3RunConfig
from agents.recipe_runner import presets_by_suite, run_agent_recipe, suite_preset, train_overrides
from agents.training import EvalConfig, TrainConfig


def adroit_quick(suite: str) -> DP3RunConfig:
    """CPU, the same budget as DP4's main job: small UNet, the episode clock as an input, 10 full-length demos
    (200 steps) with the expert's DART noise, 2000 steps at batch 32 on 2 threads, 20 episodes at steps 1000 and
    2000. On hammer's validation episodes DP3 read 35 / 90 % (training seed 0) and 15 / 30 % (seed 1) there."""
    return suite_preset(
        DP3RunConfig, suite, model=DP3Config.quick(clock_key="episode_progress"), data={"num_demos": 10},
        train=TrainConfig(steps=2000, batch_size=32, warmup_steps=100, eval_every=1000, checkpoint_every=500,
                          num_threads=2),
        eval=EvalConfig(episodes=20, best_k=1),
    )


def adroit_paper(suite: str) -> DP3RunConfig:
    """DP3/DP4's Adroit settings: UNet 512/1024/2048, horizon 4, To 2, Ta 3, batch 32 (3000 epochs on GPU)."""
    return suite_preset(
        DP3RunConfig, suite, model=DP3Config.paper(), data={"num_demos": 10},
        train=TrainConfig(steps=180_000, batch_size=32, warmup_steps=500, eval_every=6000, checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


def table_top_quick(suite: str) -> DP3RunConfig:
    """CPU minutes: small UNet, 10 demos ending at success, 1500 steps at batch 64, 20 eval episodes (MetaWorld's
    budget; ManiSkill runs with it too, not tuned there)."""
    return suite_preset(
        DP3RunConfig, suite, model=DP3Config.quick(), data={"num_demos": 10},
        train=TrainConfig(steps=1500, batch_size=64, lr=1e-4, warmup_steps=100, eval_every=500,
                          checkpoint_every=500, log_every=50),
        eval=EvalConfig(episodes=20, best_k=3),
    )


def table_top_paper(suite: str) -> DP3RunConfig:
    """DP3's settings: UNet 512/1024/2048, horizon 4, To 2, Ta 3, batch 128 (GPU)."""
    return suite_preset(
        DP3RunConfig, suite, model=DP3Config.paper(), data={"num_demos": 10},
        train=TrainConfig(steps=60_000, batch_size=128, warmup_steps=500, eval_every=6000, checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


PRESETS = presets_by_suite(adroit={"quick": adroit_quick, "paper": adroit_paper},
                           table_top={"quick": table_top_quick, "paper": table_top_paper})
"""{suite: {preset: () -> DP3RunConfig}}"""
TASK_PRESETS = {"adroit/door": {"quick": train_overrides(steps=6000, eval_every=3000)}}
"""{task: {preset: cfg -> cfg}}: door's quick budget is 6000 steps (~20 min on one core), hammer's and pen's
2000: door's validation curves still rise after step 2000 (docs/adroit_learning.md, sessions 12-15)."""


def main(argv=None, suite: str | None = None) -> dict:
    """Run DP3 on ``--task`` (default adroit/hammer); ``suite`` pins the presets (the named recipes)."""
    return run_agent_recipe("dp3", PRESETS, argv, suite=suite, task_presets=TASK_PRESETS)


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
