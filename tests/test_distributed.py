"""DDP training and split evaluation on CPU (gloo, 2 ranks): equal to one process, rank-0-only files, resume at the
same and at another world size, and a dead or hung rank that fails with a message instead of hanging.

Two runs go through real ``torchrun`` (the command the README gives); the failure and resume cases fork two ranks
from this process with torchrun's environment variables set (the same code path, without re-importing torch).
"""
from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _distributed_toys import build, preset
from _tiny_runs import tiny_recipe_args
from _training_toys import make_batches

from agents.training import Trainer

torch.set_num_threads(1)
TOYS = Path(__file__).with_name("_distributed_toys.py")
ULP_TOL = 1e-6  # 2 ranks vs 1 process after 12 AdamW steps: float summation order only (seen: 6e-8)


def _torchrun(*args: str, script: Path = TOYS, nproc: int = 2, timeout: float = 600) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", str(script),
           *args]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory):
    """One 2-rank torchrun run of the toy: 12 steps, global batch 16, checkpoints and evaluations at 6 and 12."""
    root = tmp_path_factory.mktemp("ddp")
    done = _torchrun("--run_dir", str(root / "run"), "--dump_dir", str(root / "dump"))
    assert done.returncode == 0, done.stderr[-3000:]
    return root


def _one_process(run_dir: Path, **overrides) -> Trainer:
    cfg = preset()
    model, loss = build(cfg)
    train = cfg.train if not overrides else type(cfg.train)(**{**vars(cfg.train), **overrides})
    return Trainer(model, loss, make_batches(train.seed, train.batch_size), train, run_dir, agent=cfg.agent,
                   config=cfg)


def _assert_close(a: dict, b: dict, atol: float) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=atol, msg=k)


def test_two_ranks_equal_one_process_with_the_same_global_batch(two_ranks, tmp_path):
    rank0, rank1 = (torch.load(two_ranks / "dump" / f"rank{r}.pt") for r in (0, 1))
    for key in ("model", "ema"):
        _assert_close(rank0[key], rank1[key], atol=0)  # the ranks hold the same weights, bit for bit
    single = _one_process(tmp_path / "single")
    single.fit()
    _assert_close(rank0["model"], single.model.state_dict(), atol=ULP_TOL)
    _assert_close(rank0["ema"], single.ema_model.state_dict(), atol=ULP_TOL)
    # the logged loss is the mean over the ranks' shards = the one-process loss of the whole batch
    ddp = [r for r in map(json.loads, (two_ranks / "run" / "metrics.jsonl").read_text().splitlines())
           if "train/loss_x" in r]
    one = [r for r in map(json.loads, (tmp_path / "single" / "metrics.jsonl").read_text().splitlines())
           if "train/loss_x" in r]
    assert [r["step"] for r in ddp] == [r["step"] for r in one] == [3, 6, 9, 12]
    for a, b in zip(ddp, one):
        assert a["train/loss_x"] == pytest.approx(b["train/loss_x"], rel=1e-5)


def test_only_rank_zero_writes_the_run_files(two_ranks):
    run = two_ranks / "run"
    assert sorted(p.name for p in run.iterdir()) == [".lock", "checkpoints", "config.json", "config.yaml",
                                                     "evals.jsonl", "metrics.jsonl"]
    evals = [json.loads(line) for line in (run / "evals.jsonl").read_text().splitlines()]
    assert [e["step"] for e in evals] == [6, 12]  # one record per evaluation, not one per rank
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [3, 6, 6, 9, 12, 12]  # train records at 3, 6, 9, 12 and eval records at 6, 12, once each
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_00000006", "step_00000012"]


# ---------------------------------------------------------------------------------------------------------------
# forked ranks (torchrun's environment, no re-import)

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(rank: int, world: int, port: int, argv: list[str], err_file: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    import _distributed_toys

    try:
        _distributed_toys.train(argv)
    except BaseException as err:  # noqa: BLE001 - reported to the test through the file
        Path(err_file).write_text(f"{type(err).__name__}: {err}")
        os._exit(1)
    os._exit(0)


def _fork_ranks(tmp: Path, argv: list[str], world: int = 2, timeout: float = 300, grace_s: float = 30
                ) -> tuple[list, list, float]:
    """Run the toy on ``world`` forked ranks; returns (exit codes, error texts, seconds until every rank ended or
    was killed). Ranks still alive ``grace_s`` after the first failure (a hung one) are killed."""
    ctx, port = multiprocessing.get_context("fork"), _free_port()
    errs = [tmp / f"err{r}.txt" for r in range(world)]
    procs = [ctx.Process(target=_rank_main, args=(r, world, port, argv, str(errs[r]))) for r in range(world)]
    start = time.perf_counter()
    for p in procs:
        p.start()
    deadline, first_exit = start + timeout, None
    while time.perf_counter() < deadline and any(p.is_alive() for p in procs):
        if first_exit is None and any(p.exitcode not in (None, 0) for p in procs):
            first_exit = time.perf_counter()
        if first_exit is not None and time.perf_counter() - first_exit > grace_s:
            break
        time.sleep(0.1)
    seconds = time.perf_counter() - start
    for p in procs:
        if p.is_alive():
            p.kill()
        p.join()
    return [p.exitcode for p in procs], [e.read_text() if e.exists() else "" for e in errs], seconds


def test_resume_under_two_ranks_is_bitwise_and_one_process_may_resume_too(two_ranks, tmp_path):
    run = tmp_path / "run"
    codes, _, _ = _fork_ranks(tmp_path, ["--run_dir", str(run), "--exit_at", "8"])  # killed at step 8
    assert codes[0] == 3  # (rank 1 exits at step 8 too, or fails when rank 0 is gone first)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_00000006"]
    shutil.copytree(run, tmp_path / "run_w1")
    codes, errs, _ = _fork_ranks(tmp_path, ["--run_dir", str(run), "--resume", "--dump_dir", str(tmp_path / "d")])
    assert codes == [0, 0], errs
    full = torch.load(two_ranks / "dump" / "rank0.pt")
    resumed = torch.load(tmp_path / "d" / "rank0.pt")
    for key in ("model", "ema"):
        _assert_close(resumed[key], full[key], atol=0)  # same world size: bit for bit the uninterrupted run
    evals = [json.loads(line)["step"] for line in (run / "evals.jsonl").read_text().splitlines()]
    assert evals == [6, 12]
    # another world size: the global batches, schedule and optimiser state carry over; one process finishes it
    single = _one_process(tmp_path / "run_w1", resume=True)
    single.fit()
    assert single.step == 12
    _assert_close(single.model.state_dict(), full["model"], atol=ULP_TOL)


def test_a_rank_that_dies_stops_the_others_with_a_message(tmp_path):
    codes, errs, seconds = _fork_ranks(tmp_path, ["--run_dir", str(tmp_path / "r"), "--die_rank", "1",
                                                  "--die_at", "3"])
    assert codes == [1, 7] and seconds < 120
    assert errs[0].startswith("RunFailure: rank 0 of 2 at step 3: waiting for the other processes failed"), errs[0]
    assert "--resume" in errs[0]


def test_a_hung_rank_times_out_instead_of_hanging(tmp_path):
    codes, errs, seconds = _fork_ranks(tmp_path, ["--run_dir", str(tmp_path / "r"), "--die_rank", "1",
                                                  "--die_at", "3", "--hang", "True", "--train.dist_timeout_s", "3"],
                                    grace_s=1)
    assert codes[0] == 1 and seconds < 120  # rank 1 sleeps until killed
    assert "rank 0 of 2 at step 3" in errs[0] and "train.dist_timeout_s" in errs[0], errs[0]


def test_bad_global_batch_is_a_config_error(tmp_path):
    codes, errs, _ = _fork_ranks(tmp_path, ["--run_dir", str(tmp_path / "r"), "--train.batch_size", "15"])
    assert codes == [1, 1] and "divisible by the number of processes (2)" in errs[0], errs


# ---------------------------------------------------------------------------------------------------------------

def test_two_ranks_split_the_evaluation_episodes_and_rank_zero_gathers(tmp_path):
    from _distributed_toys import evaluate

    done = _torchrun("eval", str(tmp_path / "ddp.json"), "6", "1")  # 6 episodes, 1 env per rank: 3 waves each
    assert done.returncode == 0, done.stderr[-3000:]
    evaluate(str(tmp_path / "one.json"), 6, 1)
    ddp, one = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("ddp", "one"))
    assert [e["seed"] for e in ddp["per_episode"]] == [500 + i for i in range(6)]
    assert ddp["per_episode"] == one["per_episode"]  # the same episodes, outcomes and returns, in episode order
    assert ddp["success_rate"] == one["success_rate"] and ddp["episodes"] == 6


@pytest.mark.slow
def test_the_readme_command_trains_a_recipe_on_two_processes(tmp_path, rl4d_cache):
    """``torchrun --nproc_per_node 2 recipes/dp3_metaworld.py`` at tiny sizes: demos, DDP steps, a split evaluation."""
    run = tmp_path / "run"
    args = [*tiny_recipe_args(run, eval_steps=10, episodes=2), "--eval.save_video", "False"]
    done = _torchrun(*args, script=Path(__file__).parents[1] / "recipes" / "dp3_metaworld.py", timeout=1500)
    assert done.returncode == 0, done.stderr[-3000:]
    evals = [json.loads(line) for line in (run / "evals.jsonl").read_text().splitlines()]
    assert [(e["step"], e["episodes"]) for e in evals] == [(4, 2)]
    assert "x 2 processes (batch 4 each)" in done.stdout
    assert (run / "results.md").exists() and sorted(p.name for p in (run / "checkpoints").iterdir())
