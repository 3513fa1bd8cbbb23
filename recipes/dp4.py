"""Train and evaluate DP4 (DP3 + global voxel encoder + dynamic Gaussian world model loss) on any task.

    python recipes/dp4.py                                               # quick preset, adroit/hammer, 2 CPU cores
    python recipes/dp4.py --task maniskill/PickCube-v1                  # the world model renders ManiSkill's RGB-D
    python recipes/dp4.py --task adroit/door --model.world_model rgbd   # an ablation (none|rgb|rgbd|rgbd_dynamics)
    python recipes/dp4.py --preset paper --train.device cuda --wandb.mode online
    python recipes/dp4.py --resume                                      # continue a killed run

At every evaluation and after training it writes ``<run_dir>/world_model_preview.png``, a labelled figure: per
demo window observed | rendered RGB and depth, true | predicted next RGB and depth, with per-tile L1 and a depth
colour bar in metres (a copy per evaluation in ``eval/world_model_step_<step>.png``), and ``curves.png``
(training losses and success against step). ``recipes/dp4_adroit.py`` (the main job) and
``recipes/dp4_metaworld.py`` are this recipe with the suite pinned.
"""

from __future__ import annotations

from agents.dp4 import DP4Config, DP4RunConfig
from agents.recipe_runner import presets_by_suite, run_agent_recipe, suite_preset, train_overrides
from agents.training import EvalConfig, TrainConfig


def adroit_quick(suite: str) -> DP4RunConfig:
    """The main job, <= 30 min on 2 CPU cores: small UNet, 12^3 grid, 2 renders of 32 px per step, the episode
    clock as an input, 10 demos with the expert's DART noise (hammer, door: 0.05), 2000 steps at batch 32 on 2
    threads (dynamics from step 150), one evaluation of 20 episodes at the end. Sized on validation episodes
    (docs/adroit_learning.md): DP4 on hammer read 55 % at step 1000 and 80 % at step 2000 there."""
    return suite_preset(
        DP4RunConfig, suite, model=DP4Config.quick(clock_key="episode_progress"), data={"num_demos": 10},
        train=TrainConfig(steps=2000, batch_size=32, lr=1e-4, warmup_steps=100, eval_every=2000,
                          checkpoint_every=500, log_every=50, num_threads=2),
        eval=EvalConfig(episodes=20, best_k=1),
    )


def table_top_quick(suite: str) -> DP4RunConfig:
    """CPU minutes: small UNet, 12^3 grid, 2 renders of 32 px per step, 10 demos, 1000 steps at batch 32
    (dynamics from step 150), 10 eval episodes; demos end once success has held (MetaWorld's budget; ManiSkill
    runs with it too, not tuned there)."""
    return suite_preset(
        DP4RunConfig, suite, model=DP4Config.quick(), data={"num_demos": 10},
        train=TrainConfig(steps=1000, batch_size=32, lr=1e-4, warmup_steps=100, eval_every=1000,
                          checkpoint_every=500, log_every=50),
        eval=EvalConfig(episodes=10, best_k=1),
    )


def paper(suite: str) -> DP4RunConfig:
    """DP4's settings (GPU): DP3's UNet, batch 32, 512 points, dynamics from step 500, 64^3 grid, 10 demos."""
    return suite_preset(
        DP4RunConfig, suite, model=DP4Config.paper(), data={"num_demos": 10, "num_points": 512},
        train=TrainConfig(steps=100_000, batch_size=32, warmup_steps=500, eval_every=10_000, checkpoint_every=5000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


PRESETS = presets_by_suite(adroit={"quick": adroit_quick, "paper": paper},
                           table_top={"quick": table_top_quick, "paper": paper})
"""{suite: {preset: () -> DP4RunConfig}}"""
TASK_PRESETS = {"adroit/door": {"quick": train_overrides(steps=6000, eval_every=0)}}
"""{task: {preset: cfg -> cfg}}: door's quick budget is 6000 steps (~40 min on one core), hammer's and pen's
2000: door's validation curves still rise after step 2000 (docs/adroit_learning.md, sessions 12-15)."""


def main(argv=None, suite: str | None = None) -> dict:
    """Run DP4 on ``--task`` (default adroit/hammer); ``suite`` pins the presets (the named recipes)."""
    return run_agent_recipe("dp4", PRESETS, argv, suite=suite, task_presets=TASK_PRESETS)


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
