"""DiffuView agent: chunk shapes, receding-horizon execution, FiLM by instruction, MoE top-1/top-2, the balance
loss, frozen pretrained backbone; end-to-end smoke of the pretraining and MetaWorld recipes (slow)."""

import json
import os

import pytest
import torch
from tensordict import TensorDict

from agents.diffuview import DiffuViewConfig, make_diffuview_agent
from agents.receding_horizon import RecedingHorizonPolicy
from encoders.diffuview.model_config import MultiViewModelConfig

torch.set_num_threads(1)

SHAPES = {"pixels": (16, 16, 3), "depth": (16, 16), "intrinsics": (3, 3), "extrinsics": (4, 4), "agent_pos": (4,)}
A = 3


def tiny_cfg(**overrides) -> DiffuViewConfig:
    base = {
        "backbone": MultiViewModelConfig(image_size=(16, 16), latent_resolution=16, channels=(16, 16),
                                      attention_levels=(False, True), conditioner_hidden=8),
        "text_encoder": "hash", "num_queries": 4, "qformer_dim": 32, "qformer_layers": 1, "qformer_heads": 4,
        "width": 32, "depth": 2, "num_heads": 4, "num_inference_steps": 3, "num_train_timesteps": 20,
    }
    base.update(overrides)
    return DiffuViewConfig.quick(**base)


def obs_window(b: int, to: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([[14.0, 0, 8], [0, 14.0, 8], [0, 0, 1]])
    return {
        "pixels": torch.randint(0, 256, (b, to, 16, 16, 3), generator=g, dtype=torch.uint8),
        "depth": torch.rand(b, to, 16, 16, generator=g) + 0.5,
        "intrinsics": k.expand(b, to, 3, 3).clone(),
        "extrinsics": torch.eye(4).expand(b, to, 4, 4).clone(),
        "agent_pos": torch.randn(b, to, 4, generator=g),
    }


def build(cfg=None, instruction="press the button", seed=0):
    torch.manual_seed(seed)
    policy, loss = make_diffuview_agent(cfg or tiny_cfg(), SHAPES, A, instruction)
    policy.fit_normalizers({"agent_pos": torch.randn(40, 4), "action": torch.rand(40, A) * 2 - 1})
    return policy, loss


def window_batch(policy, b=2):
    obs = obs_window(b, policy.n_obs_steps)
    return TensorDict({"obs": TensorDict(obs, [b, policy.n_obs_steps]),
                       "action": torch.rand(b, policy.horizon, A) * 2 - 1,
                       "action_is_pad": torch.zeros(b, policy.horizon, dtype=torch.bool)}, [b])


def test_predicts_chunks_of_the_right_shape_deterministically():
    policy, _ = build()
    obs = obs_window(3)
    a1 = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    a2 = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    assert a1.shape == (3, policy.horizon, A)
    assert torch.isfinite(a1).all() and torch.equal(a1, a2)
    assert policy.obs_encoder.obs_keys == ["pixels", "depth", "intrinsics", "extrinsics", "agent_pos"]
    condition = policy.encode(obs)  # token-shaped: 4 queries + 1 state token of 32 per frame, and the instruction
    assert condition["tokens"].shape == (3, 2, 4 + 1, 32) and condition["instruction"].shape == (3, 384)
    torch.testing.assert_close(condition["instruction"][2], policy.obs_encoder.instruction_emb, rtol=0, atol=0)


def test_runs_in_receding_horizon_policy():
    policy, _ = build()
    rhc = RecedingHorizonPolicy.from_policy(policy, generator=torch.Generator().manual_seed(0))
    b = 2
    one = {k: v[:, 0] for k, v in obs_window(b).items()}
    actions, calls = [], []
    predict = policy.predict_action

    def counting(obs, **kw):
        calls.append(obs["depth"].shape)
        return predict(obs, **kw)

    rhc = RecedingHorizonPolicy(counting, policy.obs_encoder.obs_keys, policy.n_obs_steps, policy.n_action_steps,
                                generator=torch.Generator().manual_seed(0))
    td = TensorDict({**one, "is_init": torch.ones(b, 1, dtype=torch.bool)}, [b])
    for _ in range(policy.n_action_steps + 1):  # crosses one re-plan
        td = rhc(td)
        actions.append(td["action"].clone())
        td = td.exclude("action")
        td.set("is_init", torch.zeros(b, 1, dtype=torch.bool))
    assert all(a.shape == (b, A) for a in actions)
    assert len(calls) == 2 and calls[0] == (b, policy.n_obs_steps, 16, 16)  # one plan per Ta steps
    assert not torch.equal(actions[0], actions[1])  # successive actions of one chunk


def test_film_makes_the_condition_depend_on_the_instruction():
    obs = obs_window(2)
    p1, _ = build(instruction="press the button")
    p2, _ = build(instruction="open the drawer")
    tokens1, tokens2 = p1.obs_encoder.tokens(obs), p2.obs_encoder.tokens(obs)
    assert (tokens1 - tokens2).abs().max() > 1e-4
    # without FiLM the observation tokens ignore the instruction (only the appended language part differs)
    q1, _ = build(tiny_cfg(use_film=False), instruction="press the button")
    q2, _ = build(tiny_cfg(use_film=False), instruction="open the drawer")
    torch.testing.assert_close(q1.obs_encoder.tokens(obs), q2.obs_encoder.tokens(obs))
    assert not torch.equal(q1.encode(obs)["instruction"], q2.encode(obs)["instruction"])


def test_instruction_embedding_is_a_saved_buffer():
    policy, _ = build(instruction="press the button")
    state = policy.state_dict()
    assert "obs_encoder.instruction_emb" in state
    fresh, _ = build(instruction=None)
    assert fresh.obs_encoder.instruction_emb.abs().sum() == 0
    fresh.load_state_dict(state)
    torch.testing.assert_close(fresh.encode(obs_window(2)).to_dict(), policy.encode(obs_window(2)).to_dict())


def test_weights_saved_under_the_old_encoder_key_names_still_load(tmp_path):
    """Checkpoints written while the UNet and Q-Former sat in a nested ``observation`` module (before the two
    encoder classes became one) name them ``obs_encoder.observation.{unet_encoder,qformer}.*``."""
    from safetensors import safe_open
    from safetensors.torch import load_model, save_model
    from torch import nn

    policy, _ = build(instruction="press the button")
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))  # weights unlike a fresh build's
    enc = policy.obs_encoder
    old_enc, nested = nn.Module(), nn.Module()  # the old module tree over the same tensors
    nested.unet_encoder, nested.qformer = enc.unet_encoder, enc.qformer
    old_enc.register_buffer("instruction_emb", enc.instruction_emb)
    old_enc.observation, old_enc.normalizer, old_enc.state_proj = nested, enc.normalizer, enc.state_proj
    old = nn.Module()
    old.obs_encoder, old.noise_net, old.action_normalizer = old_enc, policy.noise_net, policy.action_normalizer
    file = str(tmp_path / "weights.safetensors")
    save_model(old, file)  # as the checkpoint manager writes weights (tied tensors stored once)
    with safe_open(file, "pt") as f:
        assert any(k.startswith("obs_encoder.observation.qformer.") for k in f.keys())  # noqa: SIM118

    fresh, _ = build(instruction=None, seed=1)
    load_model(fresh, file, strict=True)  # as checkpoints are loaded
    state = policy.state_dict()
    for key, value in fresh.state_dict().items():
        torch.testing.assert_close(value, state[key], rtol=0, atol=0, msg=key)
    a1 = fresh.predict_action(obs_window(2), generator=torch.Generator().manual_seed(3))
    a2 = policy.predict_action(obs_window(2), generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a1, a2, rtol=0, atol=0)


@pytest.mark.parametrize("top_k", [1, 2])
def test_moe_top_k_routes_that_many_experts(top_k):
    policy, loss = build(tiny_cfg(moe_top_k=top_k))
    loss(window_batch(policy))
    assert policy.noise_net.net.last_aux["expert_indices"].shape == (2, 2, top_k)  # [depth, B, k]


def test_bad_config_is_a_clear_error():
    with pytest.raises(ValueError, match="moe_top_k"):
        tiny_cfg(moe_top_k=3)
    with pytest.raises(ValueError, match="n_obs_steps - 1 \\+ n_action_steps"):
        tiny_cfg(horizon=4, n_action_steps=4)
    with pytest.raises(ValueError, match="pixels"):
        make_diffuview_agent(tiny_cfg(), {**SHAPES, "pixels": (2, 16, 16, 3)}, A, "x")
    with pytest.raises(ValueError, match="text_dim"):
        make_diffuview_agent(tiny_cfg(), SHAPES, A, torch.zeros(10))


def test_loss_has_moe_balance_and_trains_the_routers():
    policy, loss = build()
    out = loss(window_batch(policy))
    assert {"loss_diffusion", "loss_moe_balance"} <= set(out.keys())
    assert out["moe_balance"] >= 1.0 - 1e-5  # Switch balance term: 1 = perfectly balanced, larger otherwise
    torch.testing.assert_close(out["loss_moe_balance"], 0.01 * out["moe_balance"])
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    router = policy.noise_net.net.blocks[0].moe.router.weight
    assert router.grad is not None and router.grad.abs().sum() > 0


def test_backbone_from_scratch_trains_and_freeze_flag_is_honoured():
    policy, loss = build()  # no pretrained: the backbone is trained with the policy
    unet = policy.obs_encoder.unet_encoder.model.unet
    assert all(p.requires_grad for p in unet.parameters())
    out = loss(window_batch(policy))
    out["loss_diffusion"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in unet.parameters())
    frozen, _ = build(tiny_cfg(freeze_encoder=True))
    assert not any(p.requires_grad for p in frozen.obs_encoder.unet_encoder.parameters())


# ----------------------------------------------------------------------------------------------- recipes (slow)
PRETRAIN_TINY = [
    "--data.tasks", "reach-v3", "--data.num_states", "6", "--data.views_per_state", "3",
    "--data.image_size", "16", "16", "--model.image_size", "16", "16", "--model.latent_resolution", "16",
    "--train.steps", "3", "--train.warmup_steps", "1", "--train.batch_size", "2", "--train.eval_every", "0",
    "--train.progress_bar", "False", "--wandb.mode", "disabled",
    "--eval_states", "2", "--eval_sample_steps", "2", "--eval_sources", "1", "2",
]


@pytest.fixture(scope="module")
def pretrained_run(tmp_path_factory):
    from recipes import diffuview_pretrain

    root = tmp_path_factory.mktemp("diffuview")
    old = os.environ.get("RL4D_CACHE")
    os.environ["RL4D_CACHE"] = str(root / "cache")
    try:
        result = diffuview_pretrain.main(["--run_dir", str(root / "pretrain"), *PRETRAIN_TINY])
    finally:
        if old is None:
            os.environ.pop("RL4D_CACHE")
        else:
            os.environ["RL4D_CACHE"] = old
    return root, result


@pytest.mark.slow
def test_pretrain_recipe_writes_psnr_table_grids_and_weights(pretrained_run, monkeypatch):
    import imageio.v3 as iio

    from agents.diffuview import pretrained_backbone_config
    from agents.training.checkpoint import load_weights
    from recipes import diffuview_pretrain

    root, _result = pretrained_run
    run = root / "pretrain"
    saved = json.loads((run / "results.json").read_text())
    assert [r["num_sources"] for r in saved["cross_view"]] == [1, 2]
    for row in saved["cross_view"]:
        assert 0 < row["psnr_diffusion"] < 60 and 0 < row["psnr_warp"] < 60
    assert "PSNR warp-only" in (run / "results.md").read_text()
    grid = iio.imread(run / "grid_n1.png")
    assert grid.shape[-1] in (3, 4) and grid.shape[1] > 3 * grid.shape[0] / 2  # 4 labelled columns, 2 rows
    backbone = pretrained_backbone_config(run)
    assert backbone.image_size == (16, 16)
    model = backbone.build()
    meta = load_weights(run, model, which="ema", agent="diffuview_pretrain")
    assert meta["step"] == 3
    # eval_only re-evaluates the saved EMA weights: the same table (fixed held-out states and sampling seed)
    monkeypatch.setenv("RL4D_CACHE", str(root / "cache"))
    again = diffuview_pretrain.main(["--run_dir", str(run), *PRETRAIN_TINY, "--eval_only", "True"])
    assert again["steps"] == 3
    for a, b in zip(again["cross_view"], saved["cross_view"]):
        assert a["psnr_diffusion"] == pytest.approx(b["psnr_diffusion"], abs=1e-4)
        assert a["psnr_warp"] == pytest.approx(b["psnr_warp"], abs=1e-4)


@pytest.mark.slow
def test_metaworld_recipe_with_pretrained_backbone(pretrained_run, monkeypatch):
    from agents.restore import restore_policy
    from agents.training.checkpoint import load_weights
    from encoders.diffuview.text import HashTextEncoder
    from recipes import diffuview_metaworld

    root, _ = pretrained_run
    monkeypatch.setenv("RL4D_CACHE", str(root / "cache"))
    run = root / "policy"
    summary = diffuview_metaworld.main([
        "--task", "reach-v3", "--run_dir", str(run), "--model.pretrained", str(root / "pretrain"),
        "--model.text_encoder", "hash", "--data.num_demos", "1", "--data.image_size", "24", "24",
        "--train.steps", "3", "--train.warmup_steps", "1", "--train.batch_size", "4", "--train.eval_every", "0",
        "--train.checkpoint_every", "3", "--train.progress_bar", "False",
        "--eval.episodes", "1", "--eval.best_k", "1", "--eval.max_steps", "8", "--wandb.mode", "disabled",
    ])
    assert summary["groups"][0]["task"] == "metaworld/reach-v3"
    config = json.loads((run / "config.json").read_text())
    assert config["model"]["backbone"]["image_size"] == [16, 16]  # copied from the stage-1 run
    # the restored policy carries the frozen pretrained UNet and the instruction embedding (no text model needed)
    policy, cfg, _ = restore_policy(run)
    pre = cfg.model.backbone.build()
    load_weights(root / "pretrain", pre, which="ema")
    unet = policy.obs_encoder.unet_encoder.model.unet
    for a, b in zip(unet.parameters(), pre.unet.parameters()):
        torch.testing.assert_close(a, b)
    emb = HashTextEncoder().encode(cfg_instruction(cfg.task))[0]
    torch.testing.assert_close(policy.obs_encoder.instruction_emb, emb)


def cfg_instruction(task: str) -> str:
    from envs.tasks import get_task

    return get_task(task).instruction
