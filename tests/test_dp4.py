"""DP4 agent: policy/loss keys and shapes (all ablations), gradients into the encoders, the dynamics schedule,
inference without the world model, and an end-to-end smoke run of the Adroit recipe (slow)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from agents.dp4 import WORLD_MODELS, DP4Config, DP4Loss, make_dp4_agent
from envs.tasks import get_task

torch.set_num_threads(1)

TASK = "adroit/hammer"
H = W = 24
N = 96
TO, TP = 2, 4


@pytest.fixture(scope="module")
def frames():
    """Five consecutive real observations (random actions) of the hammer env at a tiny size."""
    from envs import make_env

    env = make_env(TASK, image_size=(H, W), num_points=N, seed=0)
    try:
        td = env.reset()
        out = [td.exclude("next", "action").clone()]
        for _ in range(4):
            td = env.rand_step(td)
            td = td["next"]
            out.append(td.clone())
    finally:
        env.close()
    keys = ("agent_pos", "point_cloud", "pixels", "depth", "intrinsics", "extrinsics")
    return {k: torch.stack([f[k] for f in out]) for k in keys}


def make_batch(frames, batch_size: int = 3, action_dim: int = 26) -> TensorDict:
    """Windows starting at frames 0, 1, 2: obs (To=2 frames), next obs = the frame after the last obs."""
    starts = torch.arange(batch_size) % 3
    obs = {k: torch.stack([v[s:s + TO] for s in starts]) for k, v in frames.items()}
    nxt = {k: torch.stack([v[s + TO] for s in starts]) for k, v in frames.items() if k != "agent_pos"}
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "obs": TensorDict(obs, batch_size=[batch_size]),
            "next_obs": TensorDict(nxt, batch_size=[batch_size]),
            "action": torch.rand(batch_size, TP, action_dim, generator=g) * 2 - 1,
            "action_is_pad": torch.zeros(batch_size, TP, dtype=torch.bool),
            "next_is_pad": torch.zeros(batch_size, dtype=torch.bool),
        },
        batch_size=[batch_size],
    )


def tiny_cfg(**overrides) -> DP4Config:
    base = dict(down_dims=(16, 32), blocks_per_level=1, diffusion_step_embed_dim=16, pc_hidden_dims=(16, 32),  # noqa: C408
                pc_out_dim=16, state_hidden_dims=(16,), voxel_resolution=6, voxel_width=4, voxel_feature_dim=8,
                voxel_out_dim=16, regressor_hidden_dim=16, regressor_layers=1, deformation_hidden_dim=16,
                deformation_layers=1, render_subbatch=2, render_size=(12, 12), dynamics_start_step=3,
                num_inference_steps=2, n_groups=4)
    base.update(overrides)
    return DP4Config.quick(**base)


def build(cfg, frames):
    shapes = {k: tuple(v.shape[1:]) for k, v in frames.items()}
    policy, loss = make_dp4_agent(cfg, shapes, 26, get_task(TASK).workspace_box)
    policy.fit_normalizers({"agent_pos": frames["agent_pos"], "point_cloud": frames["point_cloud"],
                           "action": torch.rand(10, 26) * 2 - 1})
    return policy, loss


@pytest.mark.parametrize("mode", WORLD_MODELS)
def test_policy_and_loss_keys_and_shapes(frames, mode):
    torch.manual_seed(0)
    cfg = tiny_cfg(world_model=mode)
    policy, loss = build(cfg, frames)
    assert isinstance(loss, DP4Loss)
    assert (loss.world_model is None) == (mode == "none")
    enc = policy.obs_encoder
    assert enc.out_dim == TO * (cfg.pc_out_dim + 16) + cfg.voxel_out_dim
    batch = make_batch(frames)
    loss.train()
    loss.set_step(10)  # past dynamics_start_step
    out = loss(batch)
    keys = {k for k in out.keys() if k.startswith("loss_")}  # noqa: SIM118 (a TensorDict iterates its batch)
    if mode == "none":
        assert keys == {"loss_diffusion"}
    else:
        assert keys == {"loss_diffusion", "loss_gaussian_rgb", "loss_gaussian_depth", "loss_dynamics_rgb",
                        "loss_dynamics_depth"}
        wm = loss.world_model
        assert wm.regressor.local_dim == cfg.pc_hidden_dims[-1] and wm.regressor.global_dim == cfg.voxel_feature_dim
        # the world model trains the policy's own encoders
        assert wm.global_encoder is enc.global_encoder and wm.local_encoder.encoder is enc
        assert out["loss_gaussian_rgb"] > 0
        assert (out["loss_gaussian_depth"] > 0) == (mode != "rgb")
        assert (out["loss_dynamics_rgb"] > 0) == (mode == "rgbd_dynamics")
    assert batch["condition"].shape == (3, enc.out_dim)
    policy.eval()
    action = policy.predict_action(batch["obs"], generator=torch.Generator().manual_seed(0))
    assert action.shape == (3, TP, 26)
    assert torch.isfinite(action).all()


def test_world_model_gradients_reach_point_and_voxel_encoders(frames):
    torch.manual_seed(0)
    policy, loss = build(tiny_cfg(), frames)
    loss.train()
    loss.set_step(10)
    out = loss(make_batch(frames))
    wm = out["loss_gaussian_rgb"] + out["loss_gaussian_depth"] + out["loss_dynamics_rgb"] + out["loss_dynamics_depth"]
    wm.backward()
    enc = policy.obs_encoder
    point_grad = enc.local_encoder.point_mlp[0].weight.grad
    # the volume's upsampling head is used only by the world model: its gradient comes from the world model alone
    up_grad = enc.global_encoder.up[-1].weight.grad
    stem_grad = enc.global_encoder.stem[0][0].weight.grad
    assert point_grad is not None and point_grad.abs().sum() > 0
    assert up_grad is not None and up_grad.abs().sum() > 0
    assert stem_grad is not None and stem_grad.abs().sum() > 0
    # ...and the policy's UNet got none from the world-model terms
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in policy.noise_net.parameters())


def test_world_model_kept_out_of_the_point_encoder(frames):
    torch.manual_seed(0)
    policy, loss = build(tiny_cfg(world_model_trains_point_encoder=False), frames)
    loss.train()
    loss.set_step(10)
    out = loss(make_batch(frames))
    (out["loss_gaussian_rgb"] + out["loss_dynamics_rgb"]).backward()
    enc = policy.obs_encoder
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in enc.local_encoder.parameters())
    assert enc.global_encoder.stem[0][0].weight.grad.abs().sum() > 0


def test_world_model_weight_decays_and_then_the_world_model_is_skipped(frames):
    torch.manual_seed(0)
    _, loss = build(tiny_cfg(world_model_decay_start=4, world_model_decay_steps=1), frames)
    loss.train()
    batch = make_batch(frames)
    loss.set_step(4)
    half = loss(batch.clone())
    assert half["weight_gaussian_rgb"] == 0.5 and half["loss_gaussian_rgb"] > 0
    loss.set_step(5)
    off = loss(batch.clone())
    assert "loss_gaussian_rgb" not in off.keys() and off["loss_diffusion"] > 0  # noqa: SIM118 (TensorDict)
    with pytest.raises(ValueError, match="world_model_decay_steps"):
        tiny_cfg(world_model_decay_steps=-1)


def test_dynamics_off_before_start_step_and_on_after(frames):
    torch.manual_seed(0)
    _, loss = build(tiny_cfg(dynamics_start_step=3), frames)
    loss.train()
    batch = make_batch(frames)
    loss.set_step(2)
    before = loss(batch.clone())
    assert before["loss_dynamics_rgb"] == 0 and before["loss_dynamics_depth"] == 0
    assert before["dynamics_active"] == 0
    assert before["loss_gaussian_rgb"] > 0
    loss.set_step(3)  # DP4Loss passes the trainer's step on to the world model
    after = loss(batch.clone())
    assert after["dynamics_active"] == 1
    assert after["loss_dynamics_rgb"] > 0 and after["loss_dynamics_depth"] > 0


def test_inference_never_touches_the_world_model(frames):
    torch.manual_seed(0)
    policy, loss = build(tiny_cfg(), frames)
    wm = loss.world_model
    called = []
    hooks = [m.register_forward_hook(lambda *a, name=name: called.append(name))
             for name, m in (("regressor", wm.regressor), ("deformation", wm.deformation),
                             ("volume_head", policy.obs_encoder.global_encoder.up))]
    obs = make_batch(frames)["obs"]
    policy.eval()
    a1 = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    assert called == []
    # the policy owns no world-model module: deleting the loss changes nothing
    del loss, wm
    a2 = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a1, a2)
    names = {n.split(".")[0] for n, _ in policy.named_modules() if n}
    assert not names & {"regressor", "deformation"}
    for h in hooks:
        h.remove()


def test_render_preview_from_policy_features(frames):
    from agents.dp4 import world_model_preview

    torch.manual_seed(0)
    _, loss = build(tiny_cfg(), frames)
    grid = world_model_preview(loss, make_batch(frames), max_samples=2)
    assert grid.dtype.name == "uint8" and grid.shape == (2 * 12, 8 * 12, 3)


def test_labelled_preview_figure(frames, tmp_path):
    """The figure a user opens: 8 titled columns at >= 128 px a tile, per-tile L1 that is 0 for a perfect render."""
    from PIL import Image

    from world_models.preview_figure import save_preview_figure, tile_errors

    torch.manual_seed(0)
    _, loss = build(tiny_cfg(), frames)
    wm = loss.world_model.eval()
    samples = wm.preview_frames(make_batch(frames), max_samples=2)
    assert len(samples) == 2 and list(samples[0]) == list(wm.PREVIEW_COLUMNS)
    assert samples[0]["observed depth"].shape == (12, 12) and samples[0]["rendered RGB"].shape == (12, 12, 3)
    errors = tile_errors(samples[0])
    assert set(errors) == {"rendered RGB", "rendered depth", "predicted next RGB", "predicted next depth"}
    assert errors["rendered RGB"] > 0
    perfect = {**samples[0], "rendered RGB": samples[0]["observed RGB"]}
    assert tile_errors(perfect)["rendered RGB"] == 0.0
    path = save_preview_figure(samples, wm.PREVIEW_COLUMNS, tmp_path / "p.png", title="t")
    width, height = Image.open(path).size
    assert width >= 8 * 128 and height >= 2 * 128


def test_global_feature_out_of_the_condition(frames):
    """global_condition=False: the condition is local + state only, and the world model still trains the voxel
    encoder's volume (its stem gets a gradient from the world-model terms)."""
    torch.manual_seed(0)
    cfg = tiny_cfg(global_condition=False)
    policy, loss = build(cfg, frames)
    enc = policy.obs_encoder
    assert enc.out_dim == TO * (cfg.pc_out_dim + 16)
    batch = make_batch(frames)
    loss.train()
    loss.set_step(10)
    out = loss(batch)
    assert batch["condition"].shape == (3, enc.out_dim)
    out["loss_diffusion"].backward(retain_graph=True)
    assert enc.global_encoder.stem[0][0].weight.grad is None  # the policy no longer reads the voxel encoder
    (out["loss_gaussian_rgb"] + out["loss_dynamics_rgb"]).backward()
    assert enc.global_encoder.stem[0][0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="unused"):
        tiny_cfg(global_condition=False, world_model="none")


def test_config_validation():
    with pytest.raises(ValueError, match="world_model"):
        DP4Config(world_model="rgbd4")
    with pytest.raises(ValueError, match="render_subbatch"):
        DP4Config(render_subbatch=0)
    with pytest.raises(ValueError, match="point_features_key"):
        DP4Config(point_features_key="point_features")
    with pytest.raises(ValueError, match="horizon"):
        DP4Config(horizon=6)
    paper = DP4Config.paper()
    assert (paper.horizon, paper.n_obs_steps, paper.n_action_steps) == (4, 2, 3)
    assert (paper.num_train_timesteps, paper.num_inference_steps) == (100, 10)


def test_point_cloud_without_rgb_is_refused():
    with pytest.raises(ValueError, match="xyz \\+ rgb"):
        make_dp4_agent(tiny_cfg(), {"point_cloud": (N, 3), "agent_pos": (26,)}, 26, get_task(TASK).workspace_box)


@pytest.mark.slow
def test_recipe_end_to_end_smoke(tmp_path, rl4d_cache):
    """2 demos, 6 train steps (dynamics from step 3), 1 eval episode, tiny images; writes the preview PNG."""
    from recipes import dp4_adroit

    run_dir = tmp_path / "run"
    summary = dp4_adroit.main([
        "--task", "hammer", "--run_dir", str(run_dir),
        "--data.num_demos", "2", "--data.image_size", "32", "32", "--data.num_points", "128",
        "--train.steps", "6", "--train.batch_size", "4", "--train.warmup_steps", "1", "--train.eval_every", "6",
        "--train.checkpoint_every", "6", "--train.log_every", "2", "--train.progress_bar", "False",
        "--train.num_threads", "1",
        "--eval.episodes", "1", "--eval.max_steps", "12", "--eval.save_video", "False", "--eval.best_k", "1",
        "--model.down_dims", "32", "64", "--model.voxel_resolution", "8", "--model.render_size", "16", "16",
        "--model.render_subbatch", "2", "--model.dynamics_start_step", "3", "--wandb.mode", "disabled",
    ])
    preview = run_dir / "world_model_preview.png"
    assert preview.is_file() and preview.stat().st_size > 0
    # pictures at the evaluation (step 6): the run's curves and a world-model preview of that step
    assert (run_dir / "curves.png").stat().st_size > 1000
    assert (run_dir / "eval" / "world_model_step_00000006.png").stat().st_size > 1000
    import shutil

    ARTIFACTS = Path(__file__).parent / "artifacts"
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copyfile(preview, ARTIFACTS / "dp4_smoke_world_model_preview.png")
    shutil.copyfile(run_dir / "curves.png", ARTIFACTS / "dp4_smoke_curves.png")
    import json

    evals = [json.loads(line) for line in (run_dir / "evals.jsonl").read_text().splitlines()]
    assert evals and 0.0 <= evals[-1]["success_rate"] <= 1.0
    assert (run_dir / "results.md").is_file() and "adroit/hammer" in (run_dir / "results.md").read_text()
    assert summary["timings"]["train_and_eval_s"] > 0
    metrics = (run_dir / "metrics.jsonl").read_text()
    assert "loss_gaussian_rgb" in metrics and "loss_dynamics_rgb" in metrics
    from agents import load_policy  # a DP4 run restores (recipe restore_agent) and drives an env

    deployed = load_policy(run_dir)
    assert deployed.config.agent == "dp4" and deployed.point_cloud_rgb
    config = json.loads((run_dir / "config.json").read_text())  # the main job's defaults: clock input, DART demos
    assert config["model"]["clock_key"] == "episode_progress" and config["data"]["action_noise"] == 0.05
    # the training parts come back from the run dir (policy and world-model heads at the checkpoint's weights),
    # and scripts/loss_gradient_share.py measures the world model's pull on the shared encoders
    import importlib.util

    spec = importlib.util.spec_from_file_location("share", Path(__file__).parents[1] / "scripts" / "loss_gradient_share.py")
    share = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(share)
    result = share.main([str(run_dir), "--batches", "1", "--batch_size", "4"])
    for label in ("trained", "init"):
        point, voxel = result[label]["encoders.point_cloud"], result[label]["global_encoder"]
        assert point["main_norm"] > 0 and point["aux_norm"] > 0 and voxel["aux_norm"] > 0  # both losses reach both
        assert result[label]["encoders.agent_pos"]["aux_norm"] == 0  # the world model never reads the state
    assert result["trained"]["global_encoder"]["main_norm"] != result["init"]["global_encoder"]["main_norm"]
    # benchmarks/run_step_split.py times the parts of this run's own training step
    spec = importlib.util.spec_from_file_location("split", Path(__file__).parents[1] / "benchmarks" / "run_step_split.py")
    split = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(split)
    medians = split.main([str(run_dir), "--steps", "1", "--batch_size", "4"])[str(run_dir)]
    assert set(medians) == {"sample", "forward", "backward", "adamw"} and medians["backward"] > 0
    # scripts/heldout_loss.py: the diffusion loss on the run's demos vs on fresh demos of another demo seed
    spec = importlib.util.spec_from_file_location("heldout", Path(__file__).parents[1] / "scripts" / "heldout_loss.py")
    heldout = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(heldout)
    losses = heldout.main([str(run_dir), "--episodes", "1", "--batches", "1", "--batch_size", "4"])[str(run_dir)]
    assert losses["train"] > 0 and losses["heldout"] > 0 and losses["train"] != losses["heldout"]
    with pytest.raises(ValueError, match="own demo seed"):
        heldout.main([str(run_dir), "--demo_seed", "0", "--episodes", "1", "--batches", "1"])
