"""Evaluation that fails mid-episode (an env raising, a ParallelEnv worker killed or hung): a clear error, the
training run's checkpoint of that step saved, and a resume that evaluates it first; the evaluator's progress
output."""
from __future__ import annotations

import functools
import json
import sys
import time
from pathlib import Path

import pytest
import torch
from _crashing_env import OBS_DIM, make_counting_env
from _training_toys import ToyLoss, ToyModel, make_batches, small_train_config
from tensordict.nn import TensorDictModule
from torch import nn

from agents.evaluation import Evaluator
from agents.training import EvalConfig, Trainer, read_checkpoint_meta
from agents.training.user_errors import run_cli

torch.set_num_threads(1)


class _Zeros(nn.Module):
    def forward(self, agent_pos: torch.Tensor) -> torch.Tensor:
        return torch.zeros(*agent_pos.shape[:-1], OBS_DIM)


def _zero_policy(model: nn.Module) -> TensorDictModule:
    return TensorDictModule(_Zeros(), in_keys=["agent_pos"], out_keys=["action"])


def _evaluator(crash_after=None, how="raise", parallel=False, progress=False, episodes=2,
               step_timeout_s=300.0) -> Evaluator:
    cfg = EvalConfig(episodes=episodes, n_envs=2, parallel=parallel, max_steps=6, save_video=False,
                     step_timeout_s=step_timeout_s)
    return Evaluator(functools.partial(make_counting_env, crash_after, how), cfg, policy_factory=_zero_policy,
                     progress=progress)


def _trainer(run_dir, evaluator, resume=False) -> Trainer:
    torch.manual_seed(0)
    model = ToyModel()
    cfg = small_train_config(steps=20, eval_every=10, checkpoint_every=10, resume=resume)
    return Trainer(model, ToyLoss(model), make_batches(cfg.seed), cfg, run_dir, evaluate=evaluator, agent="toy")


def _running(pid: int) -> bool:
    """True while process ``pid`` exists and is not a zombie (Linux /proc)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _eval_steps(run_dir) -> list[int]:
    return [json.loads(line)["step"] for line in (run_dir / "evals.jsonl").read_text().splitlines()]


def test_the_evaluator_reports_progress_on_stderr_when_asked(capsys):
    with _evaluator(progress=True, episodes=4) as ev:
        ev(nn.Linear(1, 1), step=3)
    err = capsys.readouterr().err
    assert "eval step 3" in err and "4/4" in err and "success=0/4" in err
    with _evaluator(episodes=4) as ev:
        ev(nn.Linear(1, 1), step=3)
    assert capsys.readouterr().err == ""


def test_an_env_that_raises_mid_evaluation_leaves_a_checkpoint_whose_evaluation_runs_on_resume(
        tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["recipes/toy.py", "--run_dir", "x"])
    run = tmp_path / "r"
    with _evaluator(crash_after=3) as ev, pytest.raises(RuntimeError, match="simulated env crash"):
        _trainer(run, ev).fit()  # not a RunFailure: the traceback stays, after the line below
    err = capsys.readouterr().err
    assert "evaluation at step 10 failed (RuntimeError); checkpoint " in err
    assert "step_00000010 (step 10) is saved and its evaluation runs first when resumed: " in err
    assert "python recipes/toy.py --run_dir x --resume" in err
    ckpt = run / "checkpoints" / "step_00000010"
    assert read_checkpoint_meta(ckpt)["step"] == 10
    assert torch.load(ckpt / "state.pt", weights_only=True)["eval_pending"]
    with _evaluator() as ev:
        assert _trainer(run, ev, resume=True).fit()["step"] == 20
    assert _eval_steps(run) == [10, 20]


@pytest.mark.slow
def test_a_killed_parallel_env_worker_is_one_line_and_the_run_resumes(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["recipes/toy.py", "--run_dir", "x"])
    run = tmp_path / "r"
    with _evaluator(crash_after=3, how="kill", parallel=True) as ev:
        trainer = _trainer(run, ev)
        with pytest.raises(SystemExit) as exit_info:
            run_cli(lambda argv: trainer.fit())
    assert exit_info.value.code == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("error: evaluation at step 10 (wave 1 of 1) stopped: env worker 1 (pid "), line
    assert "was killed by SIGKILL" in line and "step_00000010 (step 10) is saved" in line, line
    assert line.endswith("python recipes/toy.py --run_dir x --resume"), line
    with _evaluator() as ev:  # serial: the resume is what is tested here, not a second start of workers
        assert _trainer(run, ev, resume=True).fit()["step"] == 20
    assert _eval_steps(run) == [10, 20]


@pytest.mark.slow
@pytest.mark.timeout(600)  # before the watchdog this test waited TorchRL's BATCHED_PIPE_TIMEOUT (10000 s)
def test_a_hung_parallel_env_worker_is_one_line_within_the_step_timeout_and_the_run_resumes(
        tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["recipes/toy.py", "--run_dir", "x"])
    run = tmp_path / "r"
    with _evaluator(crash_after=3, how="hang", parallel=True, step_timeout_s=3.0) as ev:
        ev.env.reset()  # the workers start (a minute or two on a loaded machine) before the clock does
        trainer = _trainer(run, ev)
        start = time.monotonic()
        with pytest.raises(SystemExit) as exit_info:
            run_cli(lambda argv: trainer.fit())
        assert time.monotonic() - start < 60  # 10 training steps, 3 s of waiting, a checkpoint, the clean-up
    assert exit_info.value.code == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("error: evaluation at step 10 (wave 1 of 1) stopped: env worker 1 (pid "), line
    assert "did not answer within 3 s and was killed (eval.step_timeout_s" in line, line
    assert "step_00000010 (step 10) is saved" in line and "worker 0" not in line, line
    assert line.endswith("python recipes/toy.py --run_dir x --resume"), line
    pid = int(line.split("env worker 1 (pid ")[1].split(")")[0])
    assert not _running(pid), f"the hung worker {pid} is still running"
    assert torch.load(run / "checkpoints" / "step_00000010" / "state.pt", weights_only=True)["eval_pending"]
    with _evaluator() as ev:  # serial: the resume is what is tested here, not a second start of workers
        assert _trainer(run, ev, resume=True).fit()["step"] == 20
    assert _eval_steps(run) == [10, 20]
