"""DP4 on ManiSkill through the generic recipe (``recipes/dp4.py --task maniskill/PickCube-v1``): motion-planner
demos, a few training steps with the world-model losses, one evaluation episode, the restored policy, and DP4's
Gaussian renderer against ManiSkill's own RGB-D and camera matrices.

One test: a process's first SAPIEN picture costs 25-120 s on this CPU Vulkan driver, so everything shares it.
"""

from __future__ import annotations

import json

import pytest
import torch

pytest.importorskip("mani_skill", reason="ManiSkill is not installed (scripts/install.sh installs it)")

torch.set_num_threads(1)
TASK = "maniskill/PickCube-v1"
TINY_DP4 = [
    "--data.num_demos", "1", "--data.image_size", "40", "40", "--data.num_points", "64",
    "--train.steps", "4", "--train.warmup_steps", "1", "--train.batch_size", "8", "--train.eval_every", "0",
    "--train.checkpoint_every", "4", "--train.log_every", "1", "--train.progress_bar", "False",
    "--train.num_threads", "1", "--eval.episodes", "1", "--eval.best_k", "1", "--eval.max_steps", "12",
    "--eval.save_video", "False", "--wandb.mode", "disabled",
    "--model.down_dims", "32", "64", "--model.voxel_resolution", "8", "--model.render_size", "16", "16",
    "--model.render_subbatch", "2", "--model.dynamics_start_step", "2",
]


def _splat_observed_cloud(obs: dict) -> dict:
    """Render the observed point cloud as small opaque Gaussians into the observed camera (DP4's renderer)."""
    from world_models.gaussian_renderer import render_gaussians
    from world_models.gaussians import Gaussians

    pc = obs["point_cloud"].unsqueeze(0)  # [1, N, 6] world frame
    n = pc.shape[1]
    gaussians = Gaussians(pc[..., :3], torch.tensor([1.0, 0, 0, 0]).expand(1, n, 4), torch.full((1, n, 3), 4e-3),
                          torch.full((1, n), 0.95), pc[..., 3:])
    h, w = obs["depth"].shape
    return render_gaussians(gaussians, obs["intrinsics"].unsqueeze(0), obs["extrinsics"].unsqueeze(0), h, w,
                            backend="torch")


@pytest.mark.slow
def test_dp4_trains_evaluates_and_renders_on_maniskill(tmp_path, rl4d_cache):
    from agents import load_policy
    from common.camera_geometry import backproject_depth
    from envs import make_env
    from recipes import dp4

    run_dir = tmp_path / "run"
    summary = dp4.main(["--task", TASK, "--run_dir", str(run_dir), *TINY_DP4])

    assert summary["groups"][0]["task"] == TASK
    config = json.loads((run_dir / "config.json").read_text())
    assert config["agent"] == "dp4" and config["data"]["stop_after_success"] is True  # the ManiSkill presets
    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    losses = [m for m in metrics if "train/loss_gaussian_rgb" in m]
    assert len(losses) == 4 and all(m["train/loss_gaussian_depth"] > 0 for m in losses)
    assert losses[-1]["train/loss_dynamics_rgb"] > 0  # the 4D loss renders into the next ManiSkill frame
    evals = [json.loads(line) for line in (run_dir / "evals.jsonl").read_text().splitlines()]
    assert evals[-1]["step"] == 4 and evals[-1]["episodes"] == 1
    assert (run_dir / "world_model_preview.png").stat().st_size > 1000

    deployed = load_policy(run_dir)  # restored from the registry, driven on a fresh env of the task
    assert deployed.config.task == TASK and deployed.point_cloud_rgb

    # The world model's camera convention is ManiSkill's: Gaussians at the observed cloud, rendered with the env's
    # intrinsics and OpenCV camera-to-world extrinsics, land on the pixels that saw them at the metric depth seen
    # (measured: 237 of 237 pixels covered, median depth error 1.35 cm, colour 0.026; with the extrinsics inverted
    # 82 are covered, read as OpenGL's frame none).
    env = make_env(TASK, image_size=(64, 64), num_points=2048, seed=0)
    try:
        obs = env.reset()
        lo, hi = (torch.as_tensor(b) for b in env.task.workspace_box)
    finally:
        env.close()
    out = _splat_observed_cloud(obs)
    seen = backproject_depth(obs["depth"], obs["intrinsics"], obs["extrinsics"])
    in_box = ((seen >= lo) & (seen <= hi)).all(-1) & (obs["depth"] > 0)  # the pixels the cloud came from
    covered = (out["alpha"] > 0.5) & in_box
    assert in_box.sum() > 100 and covered.sum() >= 0.9 * in_box.sum(), (int(covered.sum()), int(in_box.sum()))
    # a 4 mm Gaussian's footprint is about a pixel (~1 cm) here: on slanted faces a nearer neighbour wins by that
    depth_error = (out["depth"] - obs["depth"])[covered].abs()
    assert depth_error.median() < 0.02, float(depth_error.median())  # metres
    rgb_error = (out["rgb"] - obs["pixels"].float() / 255)[covered].abs().mean(-1)
    assert rgb_error.median() < 0.06, float(rgb_error.median())
