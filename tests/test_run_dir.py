"""Run directories: a lock per run dir (stale locks taken over), no mixing of runs, refused resumes that leave the
run's record untouched, and user errors of the recipes as one stderr line with exit status 2 and nothing left."""
from __future__ import annotations

import json
import os
import signal
import time

import pytest
import torch
from _training_toys import ToyLoss, ToyModel, make_batches, small_train_config
from torch import nn

from agents.training import CheckpointManager, CheckpointMismatchError, Trainer, save_config
from agents.training.checkpoint import NoCheckpointError
from agents.training.run_dir import LOCK_FILE, RunDirBusyError, RunDirError, claim_run_dir, hold_run_dir_lock
from agents.training.user_errors import run_cli

torch.set_num_threads(1)


def _hold_lock_in_child(run_dir) -> int:
    """A forked process that holds the run dir's lock until killed; returns its pid once it holds it."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: plain os/fcntl calls only
        try:
            os.close(r)
            with hold_run_dir_lock(run_dir):
                os.write(w, b"1")
                time.sleep(120)
        finally:
            os._exit(0)
    os.close(w)
    assert os.read(r, 1) == b"1"
    os.close(r)
    return pid


def _kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)


def test_a_run_dir_held_by_another_process_is_refused_and_a_dead_holders_lock_is_taken_over(tmp_path, capsys):
    run_dir = tmp_path / "r"
    pid = _hold_lock_in_child(run_dir)
    try:
        busy = pytest.raises(RunDirBusyError, match=f"in use by another run \\(pid {pid} ")
        with busy, claim_run_dir(run_dir, agent="toy"):
            pass
        model = ToyModel()  # the trainer takes the same lock
        trainer = Trainer(model, ToyLoss(model), make_batches(0), small_train_config(steps=2), run_dir, agent="toy")
        with pytest.raises(RunDirBusyError):
            trainer.fit()
        assert not (run_dir / "metrics.jsonl").read_text() and not (run_dir / "checkpoints").exists()
        (run_dir / "metrics.jsonl").unlink()  # the trainer's own logger opened it when it was built
    finally:
        _kill(pid)  # kill -9: the kernel drops its lock, the file still names it
    with claim_run_dir(run_dir, agent="toy"):
        assert str(os.getpid()) in (run_dir / LOCK_FILE).read_text()
    assert f"stale lock of a process that is gone (pid {pid} " in capsys.readouterr().err
    assert (run_dir / LOCK_FILE).read_text() == ""  # released cleanly


def test_a_non_empty_run_dir_is_refused_and_overwrite_moves_it_aside(tmp_path):
    run_dir = tmp_path / "seed0"
    (run_dir / "checkpoints" / "step_00000050").mkdir(parents=True)
    (run_dir / "metrics.jsonl").write_text('{"step": 50}\n')
    refused = pytest.raises(RunDirError, match="already holds a run.*--resume.*--overwrite")
    with refused, claim_run_dir(run_dir, agent="toy"):
        pass
    assert (run_dir / "metrics.jsonl").read_text() == '{"step": 50}\n'
    with claim_run_dir(run_dir, agent="toy", overwrite=True):
        assert sorted(p.name for p in run_dir.iterdir()) == [LOCK_FILE]
    (old,) = [p for p in tmp_path.iterdir() if p.name.startswith(".seed0.old-")]  # hidden: not matched by seed*
    assert (old / "metrics.jsonl").read_text() == '{"step": 50}\n' and (old / "checkpoints" / "step_00000050").is_dir()
    both = pytest.raises(RunDirError, match="give one")
    with both, claim_run_dir(run_dir, agent="toy", overwrite=True, resume=True):
        pass


def test_a_failed_start_leaves_no_run_dir(tmp_path):
    nothing = pytest.raises(NoCheckpointError, match="nothing to resume")
    with nothing, claim_run_dir(tmp_path / "typo", agent="toy", resume=True):
        pass
    with pytest.raises(KeyError), claim_run_dir(tmp_path / "r", agent="toy"):
        raise KeyError("boom")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------- through the recipes
def _tiny(run_dir, *extra):
    return ["--task", "reach-v3", "--run_dir", str(run_dir), "--data.num_demos", "2", "--train.steps", "4",
            "--train.warmup_steps", "1", "--train.batch_size", "8", "--train.eval_every", "0",
            "--train.progress_bar", "False", *extra]


def _fake_dp3_run(run_dir, argv, agent="dp3"):
    """A run dir as a DP3 recipe run leaves it (config.json, one checkpoint, metrics) without training."""
    from agents.dp3 import DP3RunConfig
    from agents.imitation import resolve_run
    from agents.training import parse_config
    from recipes import dp3

    cfg = resolve_run(parse_config(DP3RunConfig, dp3.PRESETS["metaworld"], argv, default_preset="quick"),
                      suite="metaworld")
    save_config(cfg, run_dir)
    CheckpointManager(run_dir / "checkpoints", agent=agent, config=cfg).save(4, nn.Linear(1, 1), {"x": 1})
    (run_dir / "metrics.jsonl").write_text('{"step": 4}\n')
    return {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file()}


def _files(run_dir):
    return {p.name: p.read_bytes() for p in run_dir.iterdir() if p.is_file() and p.name != LOCK_FILE}


def test_a_refused_resume_leaves_config_metrics_and_wandb_untouched(tmp_path, rl4d_cache):
    from recipes import dp3_metaworld

    run_dir = tmp_path / "run"
    before = _fake_dp3_run(run_dir, _tiny(run_dir))
    with pytest.raises(CheckpointMismatchError, match=r"train\.lr: 0\.0001 in checkpoint, 0\.0003 now"):
        dp3_metaworld.main(_tiny(run_dir, "--train.lr", "3e-4", "--resume"))
    assert _files(run_dir) == before
    assert json.loads((run_dir / "config.json").read_text())["train"]["lr"] == 1e-4
    assert not (run_dir / "wandb").exists() and not (run_dir / "wandb_id.txt").exists()
    assert not rl4d_cache.exists()  # refused before any demo was collected


def test_resuming_another_agents_run_dir_is_refused_before_anything_is_written(tmp_path, rl4d_cache):
    from recipes import dp3_metaworld

    run_dir = tmp_path / "dp4run"
    before = _fake_dp3_run(run_dir, _tiny(run_dir), agent="dp4")
    with pytest.raises(CheckpointMismatchError, match="agent 'dp4'.*this run is agent 'dp3'"):
        dp3_metaworld.main(_tiny(run_dir, "--resume"))
    assert _files(run_dir) == before and not (run_dir / "wandb").exists()


def _cli_error(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        run_cli(main, argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    return err[0]


def test_recipe_user_errors_are_one_line_exit_2_and_leave_nothing(tmp_path, capsys, rl4d_cache):
    from recipes import dp3_metaworld

    run_dir = tmp_path / "run"
    bad_task = ["--task", "hammr", "--run_dir", str(run_dir)]
    assert "unknown task 'metaworld/hammr'" in _cli_error(dp3_metaworld.main, bad_task, capsys)
    assert "unknown preset 'fast'" in _cli_error(dp3_metaworld.main, ["--preset", "fast"], capsys)
    assert "nothing to resume" in _cli_error(dp3_metaworld.main, _tiny(run_dir, "--resume"), capsys)
    if not torch.cuda.is_available():
        assert "no CUDA device" in _cli_error(dp3_metaworld.main, _tiny(run_dir, "--train.device", "cuda"), capsys)
    assert not run_dir.exists() and not (tmp_path / "cache").exists()
    _fake_dp3_run(run_dir, _tiny(run_dir))
    assert "already holds a run" in _cli_error(dp3_metaworld.main, _tiny(run_dir), capsys)


def test_diffuview_missing_pretrained_run_is_a_user_error(tmp_path):
    from agents.diffuview import pretrained_backbone_config
    from agents.training.user_errors import is_user_error

    with pytest.raises(FileNotFoundError, match="no stage-1 config.json") as e:
        pretrained_backbone_config(tmp_path / "nope")
    assert is_user_error(e.value)
