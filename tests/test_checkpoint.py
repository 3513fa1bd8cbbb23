"""Checkpoints: contents, pruning, atomicity, mismatch errors, resume == uninterrupted (also after kill -9)."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _training_toys import ToyLoss, ToyModel, make_batches, small_train_config
from safetensors.torch import load_file

from agents.training import CheckpointMismatchError, Trainer, load_weights, read_checkpoint_meta

torch.set_num_threads(1)
TOYS = Path(__file__).with_name("_training_toys.py")


def _trainer(run_dir, agent="toy", **overrides):
    torch.manual_seed(0)
    model = ToyModel()
    cfg = small_train_config(**overrides)
    return Trainer(model, ToyLoss(model), make_batches(cfg.seed, cfg.batch_size), cfg, run_dir, agent=agent)


def _assert_same_training_state(a: Trainer, b: Trainer):
    for (n, p), q in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.equal(p, q), n
    for p, q in zip(a.ema_model.state_dict().values(), b.ema_model.state_dict().values()):
        assert torch.equal(p, q)
    sa, sb = a.optimizer.state_dict()["state"], b.optimizer.state_dict()["state"]
    for k in sa:
        for name in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(sa[k][name], sb[k][name])
    assert a.scheduler.get_last_lr() == b.scheduler.get_last_lr()


def test_checkpoint_contents_and_keep_last_k(tmp_path):
    trainer = _trainer(tmp_path / "r", steps=30, checkpoint_every=5, keep_checkpoints=2)
    trainer.fit()
    ckpts = trainer.checkpoints.checkpoints()
    assert [p.name for p in ckpts] == ["step_00000025", "step_00000030"]
    older, last = ckpts
    files = {"weights.safetensors", "ema.safetensors", "state.pt", "meta.json"}
    assert {f.name for f in last.iterdir()} == files | {"optimizer.pt"}
    assert {f.name for f in older.iterdir()} == files  # only the newest keeps the optimizer state
    meta = read_checkpoint_meta(last)
    assert meta["agent"] == "toy" and meta["step"] == 30 and len(meta["fingerprint"]) == 16
    state = torch.load(last / "state.pt", weights_only=True)
    assert set(state) >= {"scheduler", "rng", "batches", "ema", "step"} and "optimizer" not in state
    assert set(torch.load(last / "optimizer.pt", weights_only=True)) == {"state", "param_groups"}
    assert state["batches"]["index"] == 30
    weights = load_file(last / "weights.safetensors")
    assert any(k.startswith("model.") or k.startswith("loss.model.") for k in weights)


def test_resume_in_process_equals_uninterrupted(tmp_path):
    full = _trainer(tmp_path / "full", steps=24, checkpoint_every=8)
    full.fit()
    part = _trainer(tmp_path / "part", steps=24, checkpoint_every=8)
    for _ in range(11):  # 11 steps, last checkpoint at 8: steps 9-11 are lost like in a crash
        part.train_step(part._next_batch())
        if part.step % 8 == 0:
            part.save_checkpoint()
    resumed = _trainer(tmp_path / "part", steps=24, checkpoint_every=8, resume=True)
    resumed.fit()
    assert resumed.step == 24
    _assert_same_training_state(full, resumed)


def test_load_weights_for_inference(tmp_path):
    trainer = _trainer(tmp_path / "r", steps=10)
    trainer.fit()
    ema, raw = ToyModel(), ToyModel()
    meta = load_weights(tmp_path / "r", ema, which="ema", agent="toy")
    load_weights(tmp_path / "r", raw, which="model")
    assert meta["step"] == 10
    assert all(torch.equal(p, q) for p, q in zip(ema.state_dict().values(), trainer.ema_model.state_dict().values()))
    assert all(torch.equal(p, q) for p, q in zip(raw.state_dict().values(), trainer.model.state_dict().values()))


def test_wrong_agent_checkpoint_is_a_clear_error(tmp_path):
    _trainer(tmp_path / "r", steps=10).fit()
    other = _trainer(tmp_path / "r", agent="dp3", steps=10, resume=True)
    with pytest.raises(CheckpointMismatchError, match="agent 'toy'.*this run is agent 'dp3'"):
        other.fit()


def test_incompatible_config_says_what_differs(tmp_path):
    _trainer(tmp_path / "r", steps=10, lr=1e-2).fit()
    other = _trainer(tmp_path / "r", steps=10, lr=3e-2, resume=True, log_every=2)  # log_every is runtime-only
    with pytest.raises(CheckpointMismatchError, match=r"lr: 0\.01 in checkpoint, 0\.03 now") as e:
        other.fit()
    assert "log_every" not in str(e.value)


def test_partial_and_temp_checkpoints_are_ignored(tmp_path):
    trainer = _trainer(tmp_path / "r", steps=10, checkpoint_every=5)
    trainer.fit()
    ck = tmp_path / "r" / "checkpoints"
    stale = ck / f".tmp-step_00000015-{_dead_pid()}"
    stale.mkdir()  # a writer killed mid-write
    (ck / "step_00000020").mkdir()           # a directory without meta.json is not a checkpoint
    resumed = _trainer(tmp_path / "r", steps=10, checkpoint_every=5)
    assert resumed.checkpoints.latest().name == "step_00000010"
    assert not stale.exists()  # stale temp dirs are cleaned up


def _run_toy(run_dir, *extra, **popen_kw):
    cmd = [sys.executable, str(TOYS), "--run_dir", str(run_dir), "--train.steps", "40",
           "--train.checkpoint_every", "5", "--train.progress_bar", "False", *extra]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, **popen_kw)


@pytest.mark.slow
def test_kill_9_and_resume_is_bitwise_equal_to_uninterrupted(tmp_path):
    ref = _run_toy(tmp_path / "ref")
    victim = _run_toy(tmp_path / "victim", "--sleep_s", "0.1")
    ck = tmp_path / "victim" / "checkpoints"
    deadline = time.time() + 120
    while time.time() < deadline and not (ck / "step_00000015" / "meta.json").exists():
        time.sleep(0.05)
    assert victim.poll() is None, victim.stderr.read().decode()
    time.sleep(0.25)  # land between checkpoints (steps 16-19)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    assert victim.returncode == -signal.SIGKILL
    steps_on_disk = max(read_checkpoint_meta(p)["step"] for p in ck.glob("step_*"))
    assert 15 <= steps_on_disk < 40
    resumed = _run_toy(tmp_path / "victim", "--train.resume", "True")
    assert resumed.wait(timeout=180) == 0, resumed.stderr.read().decode()
    assert ref.wait(timeout=180) == 0, ref.stderr.read().decode()
    for name in ("weights.safetensors", "ema.safetensors"):
        a = load_file(tmp_path / "ref" / "checkpoints" / "step_00000040" / name)
        b = load_file(ck / "step_00000040" / name)
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), (name, k)


def test_fingerprint_round_trip_via_dataclass_replace(tmp_path):
    """Resuming with a runtime-only change (more frequent logging, other device string) is allowed."""
    _trainer(tmp_path / "r", steps=10).fit()
    again = _trainer(tmp_path / "r", steps=10, resume=True, log_every=1, checkpoint_every=3)
    assert again.fit()["step"] == 10
    assert dataclasses.is_dataclass(again.cfg)


def test_field_added_since_the_checkpoint_resumes_only_at_its_default(tmp_path):
    """A checkpoint written before a config field existed (its meta lacks the key) resumes when the field is at its
    class default (the old code computed that), and is refused, naming the field, when it is not."""
    from agents.training.config import fingerprint_defaults

    trainer = _trainer(tmp_path / "r", steps=10)
    trainer.fit()
    defaults = fingerprint_defaults(trainer.cfg)
    items = read_checkpoint_meta(trainer.checkpoints.checkpoints()[-1])["fingerprint_items"]
    at_default = next(k for k, v in items.items() if k in defaults and v == defaults[k])
    off_default = next(k for k, v in items.items() if k in defaults and v != defaults[k])
    meta_path = trainer.checkpoints.checkpoints()[-1] / "meta.json"
    meta = json.loads(meta_path.read_text())
    for dropped, ok in ((at_default, True), (off_default, False)):
        changed = dict(meta, fingerprint="0" * 16, fingerprint_items={k: v for k, v in items.items() if k != dropped})
        meta_path.write_text(json.dumps(changed))
        if ok:
            assert trainer.checkpoints.verify(meta_path.parent)["step"] == 10
        else:
            with pytest.raises(CheckpointMismatchError, match=re.escape(dropped)):
                trainer.checkpoints.verify(meta_path.parent)


# ------------------------------------------------------------------------------------------- damaged checkpoints
def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _truncate(file: Path) -> None:
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])


@pytest.mark.parametrize("damage", ["weights.safetensors", "state.pt", "ema.safetensors", "nan", "meta.json"])
def test_damaged_newest_checkpoint_is_named_and_resume_falls_back(tmp_path, damage, capsys):
    from safetensors.torch import save_file

    from agents.training import CheckpointCorruptError

    _trainer(tmp_path / "r", steps=10, checkpoint_every=5).fit()
    newest = tmp_path / "r" / "checkpoints" / "step_00000010"
    if damage == "nan":  # the file is whole, its values are not
        tensors = load_file(newest / "weights.safetensors")
        name = min(k for k in tensors if tensors[k].is_floating_point())
        tensors[name][0] = float("nan")
        save_file(tensors, newest / "weights.safetensors")
        expected = r"weights\.safetensors holds NaN/Inf"
    elif damage == "meta.json":
        (newest / "meta.json").write_text("{trunc")
        expected = r"meta\.json is damaged"
    else:
        _truncate(newest / damage)
        expected = rf"{damage.replace('.', '[.]')} is damaged"
    victim = _trainer(tmp_path / "r", steps=10, checkpoint_every=5)
    with pytest.raises(CheckpointCorruptError, match=expected):
        victim.checkpoints.load(newest, victim.modules, ema_model=victim.ema.model)
    resumed = _trainer(tmp_path / "r", steps=10, checkpoint_every=5)
    if damage != "meta.json":  # an unreadable meta.json is not listed as a resumable checkpoint at all
        assert resumed.resume() and resumed.step == 5
        assert re.search(rf"skipping damaged checkpoint step_00000010: .*{expected}", capsys.readouterr().err)


def test_every_checkpoint_damaged_is_one_clear_error(tmp_path):
    from agents.training import CheckpointCorruptError

    _trainer(tmp_path / "r", steps=10, checkpoint_every=5).fit()
    for ckpt in (tmp_path / "r" / "checkpoints").iterdir():
        _truncate(ckpt / "state.pt")
    with pytest.raises(CheckpointCorruptError, match=r"every checkpoint .* is damaged \(step_00000010, step_00000005\)"):
        _trainer(tmp_path / "r", steps=10, checkpoint_every=5, resume=True).fit()


def test_resume_without_a_checkpoint_is_refused(tmp_path):
    from agents.training.checkpoint import NoCheckpointError

    with pytest.raises(NoCheckpointError, match="nothing to resume"):
        _trainer(tmp_path / "typo", steps=10, resume=True).fit()
    assert not (tmp_path / "typo" / "config.json").exists()


def test_temp_dirs_of_a_live_writer_are_kept(tmp_path):
    ck = tmp_path / "r" / "checkpoints"
    live, dead = ck / f".tmp-step_00000015-{os.getppid()}", ck / f".tmp-step_00000015-{_dead_pid()}"
    live.mkdir(parents=True)
    dead.mkdir()
    _trainer(tmp_path / "r")
    assert live.exists() and not dead.exists()


def test_a_fallback_without_optimizer_state_resumes_with_fresh_moments_and_says_so(tmp_path, capsys):
    _trainer(tmp_path / "r", steps=10, checkpoint_every=5).fit()
    ck = tmp_path / "r" / "checkpoints"
    assert not (ck / "step_00000005" / "optimizer.pt").exists() and (ck / "step_00000010" / "optimizer.pt").exists()
    _truncate(ck / "step_00000010" / "weights.safetensors")
    resumed = _trainer(tmp_path / "r", steps=10, checkpoint_every=5, resume=True)
    assert resumed.fit()["step"] == 10
    out, err = capsys.readouterr()
    assert "[rl4d] resumed from " in out and "step_00000005 at step 5" in out
    assert "skipping damaged checkpoint step_00000010" in err
    assert "step_00000005 keeps no optimizer state" in err and "fresh AdamW moments" in err
    assert (ck / "step_00000010" / "optimizer.pt").exists() and not (ck / "step_00000005" / "optimizer.pt").exists()


def test_nan_in_the_optimizer_state_is_refused_naming_the_file_and_resume_falls_back(tmp_path, capsys):
    from agents.training import CheckpointCorruptError

    _trainer(tmp_path / "r", steps=10, checkpoint_every=5).fit()
    file = tmp_path / "r" / "checkpoints" / "step_00000010" / "optimizer.pt"
    optimizer = torch.load(file, weights_only=True)
    optimizer["state"][0]["exp_avg"][0] = float("inf")
    torch.save(optimizer, file)
    victim = _trainer(tmp_path / "r", steps=10, checkpoint_every=5)
    with pytest.raises(CheckpointCorruptError, match=r"optimizer\.pt holds NaN/Inf values .*'state\.0\.exp_avg'"):
        victim.checkpoints.load(file.parent, victim.modules, ema_model=victim.ema.model)
    assert victim.resume() and victim.step == 5
    assert "skipping damaged checkpoint step_00000010" in capsys.readouterr().err


@pytest.mark.parametrize("which, file", [("ema", "ema.safetensors"), ("model", "weights.safetensors")])
def test_inference_loading_refuses_nan_or_inf_weights_naming_the_file(tmp_path, which, file):
    from safetensors.torch import save_file

    from agents.training import CheckpointCorruptError

    _trainer(tmp_path / "r", steps=5, checkpoint_every=5).fit()
    path = tmp_path / "r" / "checkpoints" / "step_00000005" / file
    tensors = load_file(path)
    name = min(k for k in tensors if tensors[k].is_floating_point())
    tensors[name].view(-1)[0] = float("inf") if which == "ema" else float("nan")
    save_file(tensors, path)
    with pytest.raises(CheckpointCorruptError, match=rf"{re.escape(str(path))} holds NaN/Inf values"):
        load_weights(tmp_path / "r", ToyModel(), which=which)


@pytest.mark.parametrize("writer", ["torch.save", "safetensors"])
def test_a_full_disk_while_checkpointing_leaves_the_previous_checkpoint_and_says_so(tmp_path, monkeypatch, writer):
    import errno

    import safetensors.torch

    from agents.training.checkpoint import CheckpointWriteError
    from agents.training.user_errors import is_run_failure

    real = torch.save if writer == "torch.save" else safetensors.torch.save_model

    def full_disk(obj, f, *args, **kwargs):  # fails (after writing a torn file) inside the step-10 checkpoint
        if "step_00000010" not in str(f):
            return real(obj, f, *args, **kwargs)
        Path(f).write_bytes(b"\0" * 64)
        if writer == "torch.save":
            raise OSError(errno.ENOSPC, "No space left on device")
        raise safetensors.SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(*((torch, "save") if writer == "torch.save" else (safetensors.torch, "save_model")),
                        full_disk)
    with pytest.raises(CheckpointWriteError, match=r"step_00000010 .*\(the disk is full\); nothing of it was kept, "
                                                   r"the newest checkpoint on disk, step_00000005, is intact") as e:
        _trainer(tmp_path / "r", steps=10, checkpoint_every=5).fit()
    assert is_run_failure(e.value)  # run_cli: one line, exit 1
    ck = tmp_path / "r" / "checkpoints"
    assert sorted(p.name for p in ck.iterdir()) == ["step_00000005"]  # no temp folder, no torn file
    monkeypatch.undo()
    resumed = _trainer(tmp_path / "r", steps=10, checkpoint_every=5, resume=True)
    assert resumed.fit()["step"] == 10 and (ck / "step_00000010" / "optimizer.pt").exists()


# ------------------------------------------------------------------------------------------- resumed records
def _steps(file: Path) -> list[int]:
    return [json.loads(line)["step"] for line in file.read_text().splitlines()]


def test_resume_drops_replayed_records_and_accumulates_wall_time(tmp_path):
    run = tmp_path / "part"
    part = _trainer(run, steps=24, checkpoint_every=8, log_every=1)
    part._fit_started = time.perf_counter() - 100.0  # as if the first process had run 100 s
    for _ in range(11):  # killed at step 11, last checkpoint at 8
        part.train_step(part._next_batch())
        part._flush_window()
        if part.step % 8 == 0:
            part.save_checkpoint()
    (run / "evals.jsonl").write_text('{"step": 8}\n{"step": 10}\n')
    resumed = _trainer(run, steps=24, checkpoint_every=8, log_every=1, resume=True)
    resumed.fit()
    assert _steps(run / "metrics.jsonl") == list(range(1, 25))  # 9-11 once, not twice
    assert _steps(run / "evals.jsonl") == [8]
    assert resumed.elapsed_s >= 100.0
    state = torch.load(run / "checkpoints" / "step_00000024" / "state.pt", weights_only=True)
    assert state["elapsed_s"] >= 100.0


class _FakeWandbRun:
    """Records what a RunLogger sends to wandb: ``sent`` is a list of (key, step)."""

    def __init__(self):
        self.sent = []

    def log(self, data, step):
        self.sent += [(k, step) for k in data]

    def finish(self):
        pass


def test_a_resume_does_not_send_the_replayed_steps_to_wandb_again(tmp_path, monkeypatch):
    from agents.training import RunLogger, WandbConfig

    runs = []
    monkeypatch.setattr(RunLogger, "_init_wandb", lambda self, config: runs.append(_FakeWandbRun()) or runs[-1])
    run = tmp_path / "part"

    def trainer(**overrides):
        torch.manual_seed(0)
        model = ToyModel()
        cfg = small_train_config(steps=24, checkpoint_every=8, log_every=1, **overrides)
        logger = RunLogger(run, WandbConfig(mode="offline"))
        return Trainer(model, ToyLoss(model), make_batches(cfg.seed, cfg.batch_size), cfg, run, agent="toy",
                       logger=logger, evaluate=lambda model: {"success_rate": 1.0})

    part = trainer()
    for _ in range(11):  # killed at step 11 (before its step-10 evaluation was logged), last checkpoint at 8
        part.train_step(part._next_batch())
        part._flush_window()
        if part.step % 8 == 0:
            part.save_checkpoint()
    part.logger.close()
    trainer(resume=True, eval_every=10).fit()
    first, resumed = runs
    assert sorted(s for k, s in first.sent if k == "train/loss") == list(range(1, 12))
    assert sorted(s for k, s in resumed.sent if k == "train/loss") == list(range(12, 25))  # 9-11 not again
    assert sorted(s for k, s in resumed.sent if k == "eval/success_rate") == [10, 20, 24]  # 10 was never sent
    assert _steps(run / "metrics.jsonl") == sorted(_steps(run / "metrics.jsonl"))


def test_nan_stop_logs_the_steps_computed_before_it(tmp_path):
    from agents.training import NonFiniteLossError

    torch.manual_seed(0)
    model = ToyModel()
    cfg = small_train_config(steps=30, log_every=50)
    trainer = Trainer(model, ToyLoss(model, nan_at=2), make_batches(cfg.seed), cfg, tmp_path / "r", agent="toy")
    with pytest.raises(NonFiniteLossError):
        trainer.fit()
    (record,) = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert record["step"] == 2 and "train/loss" in record


# ------------------------------------------------------------------------------------------- Ctrl-C
class _InterruptAt(ToyLoss):
    """Sends this process SIGINT from inside training step ``at`` (0-based), as a Ctrl-C would."""

    def __init__(self, model, at):
        super().__init__(model)
        self.at = at

    def forward(self, td):
        if self.current_step == self.at:
            os.kill(os.getpid(), signal.SIGINT)
        return super().forward(td)


def test_ctrl_c_mid_step_saves_that_step_and_prints_the_resume_command(tmp_path, capsys, monkeypatch):
    from agents.training.interrupt import TrainingInterrupted

    monkeypatch.setattr(sys, "argv", ["recipes/toy.py", "--run_dir", "x", "--overwrite"])
    full = _trainer(tmp_path / "full", steps=24, checkpoint_every=8)
    full.fit()
    torch.manual_seed(0)
    model = ToyModel()
    cfg = small_train_config(steps=24, checkpoint_every=8)
    victim = Trainer(model, _InterruptAt(model, at=10), make_batches(cfg.seed, cfg.batch_size), cfg,
                     tmp_path / "part", agent="toy")
    with pytest.raises(TrainingInterrupted):
        victim.fit()
    err = capsys.readouterr().err
    assert "step_00000011 (step 11) saved" in err and "python recipes/toy.py --run_dir x --resume" in err
    resumed = _trainer(tmp_path / "part", steps=24, checkpoint_every=8, resume=True)
    resumed.fit()
    _assert_same_training_state(full, resumed)


def test_ctrl_c_during_evaluation_evaluates_that_step_on_resume(tmp_path):
    from agents.training.interrupt import TrainingInterrupted

    calls = []

    def evaluate(model, step):
        calls.append(step)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1)  # the interrupt lands here
        return {"success_rate": 0.5}

    def trainer(resume=False):
        torch.manual_seed(0)
        model = ToyModel()
        cfg = small_train_config(steps=10, eval_every=5, checkpoint_every=10, resume=resume)
        return Trainer(model, ToyLoss(model), make_batches(cfg.seed), cfg, tmp_path / "r", evaluate=evaluate,
                       agent="toy")

    with pytest.raises(TrainingInterrupted):
        trainer().fit()
    assert read_checkpoint_meta(tmp_path / "r" / "checkpoints" / "step_00000005")["step"] == 5
    trainer(resume=True).fit()
    assert calls == [5, 5, 10] and _steps(tmp_path / "r" / "evals.jsonl") == [5, 10]
