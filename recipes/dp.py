"""Train and evaluate the 2D Diffusion Policy baseline (ResNet-18 GroupNorm + Conv1D UNet) on any task, on the same
demos, evaluation episodes and seeds as DP3 and DP4.

    python recipes/dp.py                                            # quick preset, adroit/hammer, CPU
    python recipes/dp.py --task metaworld/reach-v3
    python recipes/dp.py --task maniskill/PickCube-v1 --train.seed 1
    python recipes/dp.py --task metaworld/reach-v3 --preset paper --train.device cuda

``recipes/dp_metaworld.py`` is this recipe with the MetaWorld presets pinned (for any task).
"""

from __future__ import annotations

from agents.dp import DPConfig, DPRunConfig
from agents.recipe_runner import presets_by_suite, run_agent_recipe, suite_preset
from agents.training import EvalConfig, TrainConfig


def adroit_quick(suite: str) -> DPRunConfig:
    """CPU, DP3's and DP4's Adroit budget (the ``dp_adroit_table`` sweep): small UNet, DP3's short horizon
    (4/2/3), the episode clock as an input, 10 full-length demos with the expert's DART noise, 2000 steps at batch
    32 on 2 threads, one evaluation of 20 episodes at the end."""
    return suite_preset(
        DPRunConfig, suite, model=DPConfig.quick(horizon=4, n_obs_steps=2, n_action_steps=3,
                                                 clock_key="episode_progress"),
        data={"num_demos": 10},
        train=TrainConfig(steps=2000, batch_size=32, warmup_steps=100, eval_every=2000, checkpoint_every=500,
                          num_threads=2),
        eval=EvalConfig(episodes=20, best_k=1),
    )


def table_top_quick(suite: str) -> DPRunConfig:
    """CPU minutes: small UNet, DP3's short horizon (4/2/3) so it matches DP3's timeline, 84x84 images.

    The ResNet-18 makes a step ~6x dearer than DP3's on CPU (about 1.5 s at batch 32 on one core), so the quick
    preset gives DP about the CPU time of DP3's quick preset (600 steps at batch 32, ~15-20 min) rather than
    its step count; ``--train.steps 1500 --train.batch_size 64`` matches DP3 step for step. (MetaWorld's budget;
    ManiSkill runs with it too, not tuned there.)
    """
    return suite_preset(
        DPRunConfig, suite, model=DPConfig.quick(horizon=4, n_obs_steps=2, n_action_steps=3),
        data={"num_demos": 10},
        train=TrainConfig(steps=600, batch_size=32, warmup_steps=50, eval_every=300, checkpoint_every=300),
        eval=EvalConfig(episodes=20, best_k=3),
    )


def paper(suite: str) -> DPRunConfig:
    """Diffusion Policy's CNN settings: UNet 512/1024/2048, horizon 16, To 2, Ta 8, batch 128 (GPU)."""
    return suite_preset(
        DPRunConfig, suite, model=DPConfig.paper(), data={"num_demos": 10},
        train=TrainConfig(steps=60_000, batch_size=128, warmup_steps=500, eval_every=6000, checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


PRESETS = presets_by_suite(adroit={"quick": adroit_quick, "paper": paper},
                           table_top={"quick": table_top_quick, "paper": paper})
"""{suite: {preset: () -> DPRunConfig}}"""


def main(argv=None, suite: str | None = None) -> dict:
    """Run DP on ``--task`` (default adroit/hammer); ``suite`` pins the presets (the named recipes)."""
    return run_agent_recipe("dp", PRESETS, argv, suite=suite)


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
