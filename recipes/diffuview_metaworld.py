"""Train and evaluate the DiffuView policy on a MetaWorld task from one fixed camera.

    python recipes/diffuview_pretrain.py --run_dir runs/diffuview_pretrain/seed0         # stage 1 (once)
    python recipes/diffuview_metaworld.py --model.pretrained runs/diffuview_pretrain/seed0  # stage 2
    python recipes/diffuview_metaworld.py                      # no --model.pretrained: backbone from scratch
    python recipes/diffuview_metaworld.py --model.use_film False --model.moe_top_k 1   # ablations
    python recipes/diffuview_metaworld.py --preset paper --train.device cuda

Observations: the task's default camera (pixels, depth, intrinsics, extrinsics) + agent_pos, To frames. With
``--model.pretrained`` the backbone architecture is copied from the stage-1 run's config (so the saved config of
this run describes the network exactly) and its EMA weights are loaded; the instruction embedding is computed
once from the task's instruction and saved with the policy.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

from agents.diffuview import DiffuViewConfig, make_diffuview_agent, pretrained_backbone_config
from agents.imitation import (
    AgentParts,
    DataConfig,
    ImitationConfig,
    replace_model,
    resolve_run,
    run_imitation,
)
from agents.training import EvalConfig, TrainConfig, parse_config

DATA_KEYS = ("agent_pos", "pixels", "depth", "intrinsics", "extrinsics")


@dataclass
class DiffuViewMetaWorldConfig(ImitationConfig):
    agent: str = "diffuview"
    task: str = "button-press-v3"
    model: DiffuViewConfig = field(default_factory=DiffuViewConfig.quick)


def quick() -> DiffuViewMetaWorldConfig:
    """CPU: 10 demos ending at success, 64x64 renders (resized to the 32x32 backbone), 600 steps of batch 16
    (~1-4 s a step on one shared core with the frozen backbone)."""
    return DiffuViewMetaWorldConfig(
        model=DiffuViewConfig.quick(),
        data=DataConfig(num_demos=10, image_size=(64, 64), stop_after_success=True),
        train=TrainConfig(steps=600, batch_size=16, lr=3e-4, warmup_steps=50, eval_every=300,
                          checkpoint_every=300, log_every=25),
        eval=EvalConfig(episodes=20, best_k=2),
    )


def paper() -> DiffuViewMetaWorldConfig:
    """The paper's policy (8 MoE blocks, width 768, To 2, chunk 10, DDIM 10) on 256x256 renders (GPU)."""
    return DiffuViewMetaWorldConfig(
        model=DiffuViewConfig.paper(),
        data=DataConfig(num_demos=10, image_size=(256, 256), stop_after_success=True),
        train=TrainConfig(steps=40_000, batch_size=64, lr=1e-4, warmup_steps=1000, eval_every=4000,
                          checkpoint_every=2000),
        eval=EvalConfig(episodes=20, best_k=5),
    )


def build_agent(model: DiffuViewConfig, shapes, action_dim: int, instruction=None) -> AgentParts:
    policy, loss = make_diffuview_agent(model, shapes, action_dim, instruction)
    return AgentParts(policy, loss, sampler_keys=policy.obs_encoder.obs_keys)


def restore_agent(cfg: DiffuViewMetaWorldConfig, shapes, action_dim: int) -> AgentParts:
    """For ``agents.restore``: same network, no pretrained file and no text model needed (the checkpoint holds the
    backbone and the instruction embedding)."""
    return build_agent(dataclasses.replace(cfg.model, pretrained=None), shapes, action_dim, instruction=None)


def with_pretrained_backbone(cfg: DiffuViewMetaWorldConfig) -> DiffuViewMetaWorldConfig:
    """Copy the backbone architecture from ``model.pretrained`` (stage-1 run) into the config, and say what is
    being done with the backbone."""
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


def main(argv=None) -> dict:
    import torch

    from agents.training import resolve_device
    from envs.tasks import get_task

    cfg = parse_config(DiffuViewMetaWorldConfig, {"quick": quick, "paper": paper}, argv, default_preset="quick")
    if resolve_device(cfg.train.device).type == "cpu":
        torch.set_num_threads(1)  # CONVENTIONS.md: small ops are slower with two threads on the shared cores
    cfg = with_pretrained_backbone(resolve_run(cfg, suite="metaworld"))
    instruction = get_task(cfg.task).instruction  # == env.instruction; embedded once, stored in the policy
    return run_imitation(cfg, functools.partial(build_agent, instruction=instruction), data_keys=DATA_KEYS)


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
