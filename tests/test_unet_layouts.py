"""The trimmed UNet layout in training: runs written in the full layout (before the builder trimmed the UNet)
resume under the trimmed one with their weights, EMA and AdamW moments fitted, and go on as an uninterrupted
full-layout run does; a trimmed checkpoint resumes in the full layout too."""

from __future__ import annotations

import pytest
import torch
from _training_toys import small_train_config
from safetensors.torch import load_file
from tensordict import TensorDict

from agents.dp3 import DP3Config, make_dp3_agent
from agents.networks import conditional_unet1d
from agents.networks.conditional_unet1d import ConditionalUnet1D, SameConv1d
from agents.training import StepSeededBatches, Trainer
from agents.training.checkpoint import CheckpointMismatchError, fit_optimizer_state

torch.set_num_threads(1)

SHAPES = {"point_cloud": (32, 3), "agent_pos": (4,)}
# three widths at horizon 4: the levels run at lengths 4, 2, 1, so kernels of 5, 3 and 1 taps are kept
CFG = DP3Config.quick(down_dims=(16, 32, 64), pc_hidden_dims=(16, 32), pc_out_dim=16, state_hidden_dims=(16,),
                      diffusion_step_embed_dim=16, n_groups=4)


class FullLayoutUnet(ConditionalUnet1D):
    """The UNet as the builder made it before trimming: every kernel keeps all its taps (``horizon=None``)."""

    def __init__(self, *args, horizon=None, **kwargs):
        super().__init__(*args, **kwargs)


def sample(g: torch.Generator) -> TensorDict:
    return TensorDict({("obs", "point_cloud"): torch.rand(4, 2, 32, 3, generator=g),
                       ("obs", "agent_pos"): torch.rand(4, 2, 4, generator=g),
                       "action": torch.rand(4, 4, 4, generator=g) * 2 - 1,
                       "action_is_pad": torch.zeros(4, 4, dtype=torch.bool)}, batch_size=[4])


@pytest.fixture
def make_trainer(tmp_path, monkeypatch):
    def make(layout: str, name: str) -> Trainer:
        with monkeypatch.context() as patch:
            if layout == "full":
                patch.setattr(conditional_unet1d, "ConditionalUnet1D", FullLayoutUnet)
            torch.manual_seed(0)
            policy, loss = make_dp3_agent(CFG, SHAPES, action_dim=4)
        trimmed = any(m.weight.shape[-1] < m.full_kernel_size for m in policy.modules() if isinstance(m, SameConv1d))
        assert trimmed == (layout == "trimmed")
        cfg = small_train_config(steps=6, warmup_steps=1, checkpoint_every=3, lr=1e-3, grad_clip=1.0)
        return Trainer(policy, loss, StepSeededBatches(sample, seed=0), cfg, tmp_path / name, agent="dp3")
    return make


def losses(trainer: Trainer, steps: int) -> list[float]:
    return [trainer.train_step(trainer._next_batch())["loss_diffusion"] for _ in range(steps)]


def kept_taps(trimmed: torch.nn.Module) -> dict[str, int]:
    """``{conv name: taps}`` of a trimmed model's kernels."""
    return {name: m.weight.shape[-1] for name, m in trimmed.named_modules() if isinstance(m, SameConv1d)}


def kernels(model: torch.nn.Module, taps: dict[str, int]) -> dict[str, torch.Tensor]:
    """Every conv kernel of ``model`` (either layout) cropped to the ``taps`` the trimmed layout keeps."""
    return {name: conditional_unet1d.fit_kernel_taps(m.weight.detach(), taps[name])
            for name, m in model.named_modules() if isinstance(m, SameConv1d)}


def test_builder_trims_and_trains_like_the_full_layout(make_trainer):
    full = make_trainer("full", "full")  # the Trainer seeds the global RNG (diffusion noise): one run at a time
    full_init = {name: p.detach().clone() for name, p in full.model.named_parameters()}
    full_losses = losses(full, 6)
    trim = make_trainer("trimmed", "trim")
    n_full, n_trim = (sum(p.numel() for p in t.model.noise_net.parameters()) for t in (full, trim))
    assert n_trim < 0.7 * n_full
    taps = kept_taps(trim.model)
    assert set(taps.values()) == {1, 3, 5}
    for name, p in trim.model.named_parameters():  # same init: the trimmed kernels are the full ones' centre taps
        assert torch.equal(p, conditional_unet1d.fit_kernel_taps(full_init[name], p.shape[-1])), name
    assert losses(trim, 6) == pytest.approx(full_losses, rel=1e-5, abs=1e-7)


@pytest.mark.parametrize("before, after", [("full", "trimmed"), ("trimmed", "full")])
def test_checkpoint_of_one_layout_resumes_in_the_other(make_trainer, before, after):
    """3 steps in one layout, a checkpoint, then 3 steps resumed in the other: the same losses, raw and EMA
    weights as 6 uninterrupted full-layout steps (to float tolerance: the trimmed taps had zero gradient and zero
    moments, so AdamW moved the kept taps alike); the resumed run's checkpoints are in its own layout."""
    reference = make_trainer("full", "reference")
    expected = losses(reference, 6)

    old = make_trainer(before, "run")
    assert losses(old, 3) == pytest.approx(expected[:3], rel=1e-5, abs=1e-7)
    old.save_checkpoint()

    resumed = make_trainer(after, "run")
    assert resumed.resume() and resumed.step == 3
    moments = resumed.optimizer.state_dict()["state"]
    params = [p for g in resumed.optimizer.param_groups for p in g["params"]]
    assert all(moments[i]["exp_avg"].shape == p.shape for i, p in enumerate(params))
    assert losses(resumed, 3) == pytest.approx(expected[3:], rel=1e-5, abs=1e-7)
    taps = kept_taps((resumed if after == "trimmed" else old).model)
    for model, ref in ((resumed.model, reference.model), (resumed.ema_model, reference.ema_model)):
        for name, k in kernels(model, taps).items():
            assert torch.allclose(k, kernels(ref, taps)[name], rtol=1e-5, atol=1e-7), name
    if after == "full":  # the taps the trimmed run never had are still exactly zero (zero gradient and moments)
        old_run = dict(reference.model.named_modules())
        for name, m in resumed.model.named_modules():
            cut = (m.weight.shape[-1] - taps[name]) // 2 if isinstance(m, SameConv1d) else 0
            if cut:
                assert m.weight[..., :cut].abs().max() == 0 and m.weight[..., -cut:].abs().max() == 0, name
                assert old_run[name].weight[..., :cut].abs().max() > 0  # a full-layout run's: random, unused

    path = resumed.save_checkpoint()  # in the resumed run's own layout: weights, EMA and moments
    for file, module in (("weights", resumed.modules), ("ema", resumed.ema_model)):
        own = module.state_dict()
        assert {name: t.shape for name, t in load_file(str(path / f"{file}.safetensors")).items()} == {
            name: own[name].shape for name in load_file(str(path / f"{file}.safetensors"))}
    saved_moments = torch.load(path / "optimizer.pt", weights_only=True)["state"]
    assert all(saved_moments[i]["exp_avg_sq"].shape == p.shape for i, p in enumerate(params))


def test_optimizer_state_that_fits_no_layout_is_a_mismatch_error(make_trainer):
    trainer = make_trainer("trimmed", "run")
    losses(trainer, 1)
    state = trainer.optimizer.state_dict()
    first = state["state"][0]
    first["exp_avg"] = torch.zeros(first["exp_avg"].shape[0] + 1, *first["exp_avg"].shape[1:])
    with pytest.raises(CheckpointMismatchError, match="exp_avg.*for parameter 'model\\."):
        fit_optimizer_state(state, trainer.optimizer, trainer.modules)


@pytest.mark.parametrize("which", ["ema", "model"])
def test_full_layout_checkpoint_restores_into_the_trimmed_policy(make_trainer, which):
    """``load_weights`` (what ``restore_policy`` and ``load_policy`` use) fits an old run's kernels: same actions."""
    from agents.training.checkpoint import load_weights

    old = make_trainer("full", "old")
    losses(old, 2)
    path = old.save_checkpoint()
    source = old.ema_model if which == "ema" else old.model
    torch.manual_seed(1)
    policy, _ = make_dp3_agent(CFG, SHAPES, action_dim=4)
    load_weights(path, policy, which=which, agent="dp3")
    x, t, cond = torch.randn(3, 4, 4), torch.tensor([0, 40, 99]), torch.randn(3, policy.obs_encoder.out_dim)
    with torch.no_grad():
        assert torch.allclose(policy.noise_net(x, t, cond), source.noise_net(x, t, cond), atol=1e-5)
        td = sample(torch.Generator().manual_seed(3))["obs"]
        assert torch.allclose(policy.encode(td), source.encode(td), atol=1e-6)
