"""Train and evaluate the DiffuView policy on any task from one fixed camera.

    python recipes/diffuview_pretrain.py --run_dir runs/diffuview_pretrain/seed0           # stage 1 (once)
    python recipes/diffuview.py --task metaworld/button-press-v3 --model.pretrained runs/diffuview_pretrain/seed0
    python recipes/diffuview.py --task maniskill/PickCube-v1    # no --model.pretrained: backbone from scratch
    python recipes/diffuview.py --model.use_film False --model.moe_top_k 1                  # ablations
    python recipes/diffuview.py --preset paper --train.device cuda

Observations: the task's default camera (pixels, depth, intrinsics, extrinsics) + agent_pos, To frames. With
``--model.pretrained`` the backbone architecture is copied from the stage-1 run's config (so the saved config of
this run describes the network exactly) and its EMA weights are loaded; the instruction embedding is computed
once from the task's instruction and saved with the policy. ``recipes/diffuview_metaworld.py`` is this recipe with
the suite pinned to MetaWorld.
"""

from __future__ import annotations

from agents.diffuview import DiffuViewConfig, DiffuViewRunConfig
from agents.imitation import replace_model
from agents.recipe_runner import presets_by_suite, run_agent_recipe, suite_preset
from agents.training import EvalConfig, TrainConfig


def quick(suite: str) -> DiffuViewRunConfig:
    """CPU: 10 demos (ending at success where the suite does), 64x64 renders (resized to the 32x32 backbone),
    600 steps of batch 16 (~1-4 s a step on one shared core with the frozen backbone)."""
    return suite_preset(
        DiffuViewRunConfig, suite, model=DiffuViewConfig.quick(), data={"num_demos": 10, "image_size": (64, 64)},
        train=TrainConfig(steps=600, batch_size=16, lr=3e-4, warmup_steps=50, eval_every=300,
                          checkpoint_every=300, log_every=25),
        eval=EvalConfig(episodes=20, best_k=2),
    )


def paper(suite: str) -> DiffuViewRunConfig:
    """The paper's policy (8 MoE blocks, width 768, To 2, chunk 10, DDIM 10) on 256x256 renders (GPU)."""
    return suite_preset(
        DiffuViewRunConfig, suite, model=DiffuViewConfig.paper(), data={"num_demos": 10, "image_size": (256, 256)},
        train=TrainConfig(steps=40_000, batch_size=64, lr=1e-4, warmup_steps=1000, eval_every=4000,
                          checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


PRESETS = presets_by_suite(adroit={"quick": quick, "paper": paper}, table_top={"quick": quick, "paper": paper})
"""{suite: {preset: () -> DiffuViewRunConfig}}"""


def with_pretrained_backbone(cfg: DiffuViewRunConfig) -> DiffuViewRunConfig:
    """Copy the backbone architecture from ``model.pretrained`` (stage-1 run) into the config, and say what is
    being done with the backbone."""
    from agents.diffuview import pretrained_backbone_config

    if not cfg.model.pretrained:
        print("[rl4d] DiffuView: no --model.pretrained given: the UNet backbone starts FROM SCRATCH (random init, "
              "trained with the policy unless --model.freeze_encoder True) - the 'without pretraining' ablation")
        return cfg
    saved = pretrained_backbone_config(cfg.model.pretrained)
    if saved.use_plucker != cfg.model.use_plucker:
        raise ValueError(f"model.use_plucker={cfg.model.use_plucker} but {cfg.model.pretrained} was pretrained with "
                         f"use_plucker={saved.use_plucker}; pretrain a matching backbone for this ablation")
    frozen = cfg.model.freeze_encoder is not False
    print(f"[rl4d] DiffuView: UNet backbone from {cfg.model.pretrained} "
          f"({'frozen' if frozen else 'fine-tuned'})")
    return replace_model(cfg, backbone=saved)


def prepare(cfg: DiffuViewRunConfig) -> DiffuViewRunConfig:
    """One torch thread on a CPU (CONVENTIONS.md: small ops are slower with two on the shared cores), then the
    pretrained backbone's architecture."""
    import torch

    from agents.training import resolve_device

    if resolve_device(cfg.train.device).type == "cpu":
        torch.set_num_threads(1)
    return with_pretrained_backbone(cfg)


def main(argv=None, suite: str | None = None) -> dict:
    """Run DiffuView on ``--task`` (default metaworld/button-press-v3); ``suite`` pins the presets."""
    return run_agent_recipe("diffuview", PRESETS, argv, suite=suite, default_suite="metaworld", prepare=prepare)


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
