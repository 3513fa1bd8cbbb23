"""Trainer on a toy regression: loss goes down, EMA, NaN handling, evaluation hook, logging, epochs."""
from __future__ import annotations

import hashlib
import json

import pytest
import torch
from _training_toys import ToyLoss, ToyModel, make_batches, small_train_config

from agents.training import NonFiniteLossError, Trainer

torch.set_num_threads(1)


def _trainer(tmp_path, name="run", evaluate=None, nan_at=-1, **cfg_overrides):
    torch.manual_seed(0)
    model = ToyModel()
    cfg = small_train_config(**cfg_overrides)
    return Trainer(model, ToyLoss(model, nan_at=nan_at), make_batches(cfg.seed, cfg.batch_size), cfg,
                   tmp_path / name, evaluate=evaluate, agent="toy")


def _records(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_trainer_reduces_loss_and_logs_jsonl(tmp_path):
    trainer = _trainer(tmp_path, steps=60, log_every=10, lr=2e-2)
    out = trainer.fit()
    recs = [r for r in _records(tmp_path / "run" / "metrics.jsonl") if "train/loss_x" in r]
    assert len(recs) == 6 and out["step"] == 60
    assert recs[-1]["train/loss_x"] < 0.5 * recs[0]["train/loss_x"]
    assert "train/abs_err" in recs[0] and "train/lr" in recs[0] and "train/grad_norm" in recs[0]
    assert (tmp_path / "run" / "config.json").exists()
    assert recs[0]["train/num_threads"] == 1 and "train/num_threads" not in recs[1]  # logged once per fit()


def test_num_threads_applied_by_trainer_and_none_leaves_torch_alone(tmp_path):
    from agents.training import apply_num_threads

    try:
        trainer = _trainer(tmp_path, name="t2", steps=2, warmup_steps=0, num_threads=2)
        assert torch.get_num_threads() == 2 and trainer.num_threads == 2
        assert apply_num_threads(small_train_config(num_threads=None)) == 2  # None: unchanged
    finally:
        torch.set_num_threads(1)


def test_fused_adamw_matches_the_default_loop_to_float_tolerance(tmp_path):
    from agents.training.trainer import make_adamw

    trainer = _trainer(tmp_path, name="f", steps=2, warmup_steps=0)
    assert trainer.optimizer.defaults["fused"] is True
    torch.manual_seed(0)
    shapes = [(64, 32), (32,), (8, 3, 5)]
    start = [torch.randn(s) for s in shapes]
    grads = [[torch.randn(s) * 10.0 ** -(i % 7) for s in shapes] for i in range(20)]
    cfg = small_train_config(lr=1e-3, weight_decay=1e-6)
    results = []
    for fused in (True, False):
        params = [torch.nn.Parameter(t.clone()) for t in start]
        opt = make_adamw(params, cfg) if fused else torch.optim.AdamW(
            params, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay)
        for gs in grads:
            for p, g in zip(params, gs):
                p.grad = g.clone()
            opt.step()
        results.append(params)
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_set_step_hook_and_warmup_cosine_lr(tmp_path):
    trainer = _trainer(tmp_path, steps=20, warmup_steps=5, lr=1e-2)
    lrs = []
    for _ in range(20):
        trainer.train_step(trainer._next_batch())
        lrs.append(trainer.optimizer.param_groups[0]["lr"])
    assert trainer.loss_module.current_step == 19  # set_step got the 0-based step index
    assert lrs[3] == pytest.approx(1e-2 * 4 / 5) and max(lrs) == pytest.approx(1e-2)
    assert lrs[-1] == pytest.approx(0.0, abs=1e-12)  # cosine reaches 0 at the last step


def test_ema_differs_from_raw_weights_and_follows_them(tmp_path):
    trainer = _trainer(tmp_path, steps=40)
    init = [p.detach().clone() for p in trainer.model.parameters()]
    trainer.fit()
    raw = [p.detach() for p in trainer.model.parameters()]
    ema = list(trainer.ema_model.parameters())
    assert trainer.ema_model is not trainer.model and not trainer.ema_model.training
    assert any(not torch.equal(r, e) for r, e in zip(raw, ema))
    # EMA moved from the init towards the trained weights: closer to raw than the init is
    d_ema = sum(float((r - e).norm()) for r, e in zip(raw, ema))
    d_init = sum(float((r - i).norm()) for r, i in zip(raw, init))
    assert d_ema < d_init
    assert torch.equal(trainer.ema_model.calls, trainer.model.calls)  # buffers copied


def test_nan_loss_is_a_clear_error_and_last_checkpoint_is_intact(tmp_path):
    trainer = _trainer(tmp_path, nan_at=13, steps=30, checkpoint_every=5)
    with pytest.raises(NonFiniteLossError, match=r"step 13 .*loss_x"):
        trainer.fit()
    ckpts = trainer.checkpoints.checkpoints()
    assert [p.name for p in ckpts][-1] == "step_00000010"  # nothing written after the good one
    before = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in ckpts[-1].iterdir()}
    fresh = _trainer(tmp_path, name="run")  # same run dir, resume the intact checkpoint
    assert fresh.resume() and fresh.step == 10
    after = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in ckpts[-1].iterdir()}
    assert before == after
    assert not list((tmp_path / "run" / "checkpoints").glob(".tmp-*"))


def test_nan_step_applies_no_update(tmp_path):
    trainer = _trainer(tmp_path, nan_at=3, steps=10)
    for _ in range(3):
        trainer.train_step(trainer._next_batch())
    snap = [p.detach().clone() for p in trainer.model.parameters()]
    with pytest.raises(NonFiniteLossError):
        trainer.train_step(trainer._next_batch())
    assert all(torch.equal(a, b) for a, b in zip(snap, trainer.model.parameters()))
    assert trainer.step == 3


def test_evaluate_gets_ema_model_and_does_not_change_training(tmp_path):
    seen = []

    def evaluate(model, step):
        seen.append((step, model))
        torch.rand(100)  # consumes RNG: must not leak into training
        return {"success_rate": step / 100.0}

    with_eval = _trainer(tmp_path, name="a", evaluate=evaluate, steps=30, eval_every=10)
    with_eval.fit()
    without = _trainer(tmp_path, name="b", steps=30)
    without.fit()
    assert [s for s, _ in seen] == [10, 20, 30] and all(m is with_eval.ema_model for _, m in seen)
    for p, q in zip(with_eval.model.parameters(), without.model.parameters()):
        assert torch.equal(p, q)
    evals = _records(tmp_path / "a" / "evals.jsonl")
    assert [e["step"] for e in evals] == [10, 20, 30] and evals[-1]["success_rate"] == 0.3


def test_epochs_mode_counts_len_of_source(tmp_path):
    torch.manual_seed(0)
    model = ToyModel()
    cfg = small_train_config(steps=None, epochs=3, warmup_steps=0)
    trainer = Trainer(model, ToyLoss(model), make_batches(0, 8, length=4), cfg, tmp_path / "e", agent="toy")
    out = trainer.fit()
    assert trainer.total_steps == 12 and out["step"] == 12 and trainer.epoch == 2


def test_loss_without_loss_keys_is_a_clear_error(tmp_path):
    from tensordict import TensorDict
    from torchrl.objectives import LossModule

    class NoLoss(LossModule):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, td):
            return TensorDict({"mse": self.m(td["x"]).pow(2).mean()}, batch_size=[])

    model = ToyModel()
    cfg = small_train_config(steps=2, warmup_steps=0)
    trainer = Trainer(model, NoLoss(model), make_batches(0), cfg, tmp_path / "n", agent="toy")
    with pytest.raises(KeyError, match="no 'loss_\\*' entries.*mse"):
        trainer.fit()


def test_wandb_offline_writes_inside_run_dir(tmp_path, monkeypatch):
    from agents.training import RunLogger, WandbConfig

    monkeypatch.delenv("WANDB_DIR", raising=False)
    logger = RunLogger(tmp_path / "w", WandbConfig(mode="offline", project="rl4d-test"), config={"a": 1})
    logger.log({"train/loss": torch.tensor(0.5)}, step=1)
    logger.close()
    assert list((tmp_path / "w" / "wandb").glob("offline-run-*"))
    assert _records(tmp_path / "w" / "metrics.jsonl")[0]["train/loss"] == 0.5


def test_trainer_with_the_project_dp3_loss_resumes_bitwise(tmp_path):
    """The real DP3 policy + DiffusionLoss (tiny sizes) through Trainer, checkpoint and resume."""
    from tensordict import TensorDict

    from agents.dp3 import DP3Config, make_dp3_agent
    from agents.training import StepSeededBatches

    cfg_dp3 = DP3Config.quick(down_dims=(16, 32), pc_hidden_dims=(16, 32), pc_out_dim=16, state_hidden_dims=(16,),
                              diffusion_step_embed_dim=16, n_groups=4)

    def build():
        torch.manual_seed(0)
        policy, loss = make_dp3_agent(cfg_dp3, {"point_cloud": (32, 3), "agent_pos": (4,)}, action_dim=4)
        return policy, loss

    def sample(g):
        return TensorDict({("obs", "point_cloud"): torch.rand(4, 2, 32, 3, generator=g),
                           ("obs", "agent_pos"): torch.rand(4, 2, 4, generator=g),
                           "action": torch.rand(4, 4, 4, generator=g) * 2 - 1,
                           "action_is_pad": torch.zeros(4, 4, dtype=torch.bool)}, batch_size=[4])

    def trainer(name, **kw):
        policy, loss = build()
        cfg = small_train_config(steps=6, warmup_steps=1, checkpoint_every=3, lr=1e-3, **kw)
        return Trainer(policy, loss, StepSeededBatches(sample, seed=0), cfg, tmp_path / name, agent="dp3")

    full = trainer("full")
    out = full.fit()
    assert out["step"] == 6 and "train/loss_diffusion" in out
    part = trainer("part")
    for _ in range(4):  # crash after step 4; last checkpoint at 3
        part.train_step(part._next_batch())
        if part.step == 3:
            part.save_checkpoint()
    resumed = trainer("part", resume=True)
    resumed.fit()
    for p, q in zip(full.ema_model.state_dict().values(), resumed.ema_model.state_dict().values()):
        assert torch.equal(p, q)
