"""The DP4 - DP3 bootstrap interval (agents/bootstrap.py, recipes/compare_agents.py) on synthetic run dirs."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents.bootstrap import bootstrap_difference, compare_agents, final_episodes
from recipes.compare_agents import main as compare_main


def _write_run(root: Path, agent: str, task: str, seed: int, successes, first_episode_seed: int = 100000) -> Path:
    """A run dir as the trainer leaves it: config.json, evals.jsonl and the final eval record with per-episode rows."""
    rd = root / agent / task / f"seed{seed}"
    (rd / "eval").mkdir(parents=True)
    (rd / "config.json").write_text(json.dumps({"agent": agent, "task": task, "train": {"seed": seed}}))
    rate = float(np.mean(successes))
    (rd / "evals.jsonl").write_text(json.dumps({"step": 500, "success_rate": 0.0}) + "\n"
                                    + json.dumps({"step": 2000, "success_rate": rate}) + "\n")
    per_episode = [{"seed": first_episode_seed + i, "success": bool(s), "success_any": True}
                   for i, s in enumerate(successes)]
    (rd / "eval" / "eval_step_00002000.json").write_text(json.dumps({"step": 2000, "per_episode": per_episode}))
    return rd


def test_final_episodes_reads_the_last_evaluation(tmp_path):
    rd = _write_run(tmp_path, "dp4", "adroit/hammer", 0, [1, 0, 1])
    run = final_episodes(rd)
    assert (run.agent, run.task, run.seed, run.step) == ("dp4", "adroit/hammer", 0, 2000)
    assert run.outcomes == {100000: 1.0, 100001: 0.0, 100002: 1.0}
    assert set(final_episodes(rd, key="success_any").outcomes.values()) == {1.0}


def test_a_sure_gap_has_an_interval_above_zero_and_equal_agents_straddle_it():
    rng = np.random.default_rng(0)
    strong = (rng.random((3, 20)) < 0.9).astype(float)
    weak = (rng.random((3, 20)) < 0.4).astype(float)
    gap = bootstrap_difference(strong, weak)
    assert gap["ci_low"] > 0 and gap["p_not_greater"] < 0.01
    assert gap["ci_low"] < gap["difference"] < gap["ci_high"]
    same = bootstrap_difference(strong, strong.copy())
    assert same["difference"] == 0 and same["ci_low"] <= 0 <= same["ci_high"]
    certain = bootstrap_difference(np.ones((3, 20)), np.zeros((3, 20)))
    assert certain["ci_low"] == certain["ci_high"] == 1.0 and certain["p_not_greater"] == 0.0


def test_episodes_are_resampled_jointly_so_shared_hard_episodes_cancel():
    """Both agents fail the same hard episodes: the paired spread is that of the per-episode difference, not of each."""
    hard = np.zeros(40)
    hard[:20] = 1.0  # half the episodes are easy for both
    a = hard[None].copy()
    b = hard[None].copy()
    a[0, 20:24] = 1.0  # A also solves 4 of the hard ones
    res = bootstrap_difference(a, b, n_boot=20_000)
    d = a[0] - b[0]
    expected_std = d.std(ddof=0) / np.sqrt(len(d))
    assert res["boot_std"] == pytest.approx(expected_std, rel=0.1)
    unpaired_std = np.sqrt(a.var() / 40 + b.var() / 40)
    assert res["boot_std"] < 0.6 * unpaired_std


def test_compare_agents_rows_per_task_and_mean_and_cli(tmp_path, capsys):
    for seed in range(3):
        _write_run(tmp_path, "dp4", "adroit/hammer", seed, [1] * 18 + [0] * 2)
        _write_run(tmp_path, "dp3", "adroit/hammer", seed, [1] * 10 + [0] * 10)
        _write_run(tmp_path, "dp4", "adroit/door", seed, [1] * 8 + [0] * 12)
        _write_run(tmp_path, "dp3", "adroit/door", seed, [1] * 9 + [0] * 11)
    dirs = sorted(str(p) for p in tmp_path.glob("*/*/*/seed*"))
    rows = compare_agents([final_episodes(d) for d in dirs], "dp4", "dp3", n_boot=2000)
    by_task = {r["task"]: r for r in rows}
    assert set(by_task) == {"adroit/door", "adroit/hammer", "mean over tasks"}
    assert by_task["adroit/hammer"]["difference"] == pytest.approx(0.4)
    assert by_task["adroit/door"]["difference"] == pytest.approx(-0.05)
    assert by_task["mean over tasks"]["difference"] == pytest.approx(0.175)
    assert by_task["adroit/hammer"]["ci_low"] > 0 > by_task["adroit/door"]["ci_low"]

    out = tmp_path / "table"
    assert compare_main([*dirs, "--a", "dp4", "--b", "dp3", "--n_boot", "500", "--out_dir", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| adroit/hammer | 3 | 3 | 20 | 90.0 | 50.0 | +40.0 |" in printed
    assert json.loads((out / "comparison.json").read_text())["rows"][0]["task"] == "adroit/door"


def _write_viewshift(out: Path, runs: dict, angles=(0, 30)) -> Path:
    """A viewshift_eval.py output dir: viewshift.json and ``<label>/shift_<angle>/eval_0001.json`` per run; at
    angle a, run ``label`` succeeds on the episodes ``runs[label][a]``."""
    records = []
    for label, by_angle in runs.items():
        agent, seed = label.split("_seed")
        records.append({"run_dir": f"/runs/{label}", "agent": agent, "task": "adroit/door", "seed": int(seed),
                        "label": label})
        for angle in angles:
            (out / label / f"shift_{angle}").mkdir(parents=True)
            per_episode = [{"seed": 100000 + i, "success": bool(x), "success_any": bool(x)}
                           for i, x in enumerate(by_angle[angle])]
            (out / label / f"shift_{angle}" / "eval_0001.json").write_text(json.dumps({"per_episode": per_episode}))
    (out / "viewshift.json").write_text(json.dumps({"angles": list(angles), "runs": records}))
    return out


def test_re_evaluated_checkpoints_compare_from_a_viewshift_dir(tmp_path, capsys):
    out = _write_viewshift(tmp_path / "vs", {
        "dp4_seed0": {0: [1, 1, 1, 0], 30: [0, 0, 0, 0]}, "dp4_seed1": {0: [1, 1, 0, 0], 30: [1, 0, 0, 0]},
        "dp3_seed0": {0: [1, 0, 0, 0], 30: [1, 1, 0, 0]},
    })
    assert compare_main(["--viewshift", str(out), "--a", "dp4", "--b", "dp3", "--n_boot", "200"]) == 0
    assert "| adroit/door | 2 | 1 | 4 | 62.5 | 25.0 | +37.5 |" in capsys.readouterr().out
    assert compare_main(["--viewshift", str(out), "--angle", "30", "--a", "dp4", "--b", "dp3", "--n_boot", "200"]) == 0
    assert "| adroit/door | 2 | 1 | 4 | 12.5 | 50.0 | -37.5 |" in capsys.readouterr().out
    assert compare_main(["--viewshift", str(out), "--angle", "45", "--a", "dp4", "--b", "dp3"]) == 2
    assert "no evaluation at shift 45 deg" in capsys.readouterr().err
    assert compare_main(["--viewshift", str(tmp_path), "--a", "dp4", "--b", "dp3"]) == 2
    assert "not a viewshift_eval.py output dir" in capsys.readouterr().err


def test_runs_on_other_episodes_or_a_missing_agent_are_one_line_errors(tmp_path, capsys):
    a = _write_run(tmp_path, "dp4", "adroit/hammer", 0, [1, 1, 0])
    b = _write_run(tmp_path, "dp3", "adroit/hammer", 0, [1, 0, 0], first_episode_seed=200000)
    assert compare_main([str(a), str(b), "--a", "dp4", "--b", "dp3"]) == 2
    assert "evaluated on other episodes" in capsys.readouterr().err
    assert compare_main([str(a), "--a", "dp4", "--b", "dp3"]) == 2
    assert "no dp3 run on adroit/hammer" in capsys.readouterr().err


def test_an_ablation_is_not_pooled_with_its_baseline(tmp_path, capsys):
    base = [_write_run(tmp_path, a, "adroit/door", s, [1, 0]) for a in ("dp4", "dp3") for s in (0, 1)]
    ablation = _write_run(tmp_path / "ablation", "dp4", "adroit/door", 2, [0, 0])
    cfg = json.loads((ablation / "config.json").read_text())
    (ablation / "config.json").write_text(json.dumps({**cfg, "model": {"world_model": "none"}}))
    for rd in base:  # the baseline runs record the default
        cfg = json.loads((rd / "config.json").read_text())
        (rd / "config.json").write_text(json.dumps({**cfg, "model": {"world_model": "rgbd_dynamics"}}))
    assert compare_main([*map(str, base), str(ablation), "--a", "dp4", "--b", "dp3"]) == 2
    assert "the runs of dp4 on adroit/door differ in model.world_model" in capsys.readouterr().err
    assert compare_main([*map(str, base), "--a", "dp4", "--b", "dp3"]) in (0, None)
