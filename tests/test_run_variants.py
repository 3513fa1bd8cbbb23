"""Runs of one agent and task that differ in a setting are variants, not seeds: tables split them into rows
(agents/run_variants.py, summarize_runs, viewshift_eval.group_runs) and compare_agents refuses to pool them."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents.evaluation import results_table, summarize_runs
from agents.run_variants import check_one_variant, config_differences, variant_labels

BASE = {"agent": "dp4", "task": "adroit/door", "run_dir": "x", "train": {"seed": 0, "steps": 2000, "num_threads": 1},
        "model": {"world_model": "rgbd_dynamics", "down_dims": [64, 128]}, "wandb": {"name": "a"}}


def _cfg(seed=0, **model):
    return {**BASE, "run_dir": f"runs/s{seed}", "train": {**BASE["train"], "seed": seed},
            "model": {**BASE["model"], **model}, "wandb": {"name": f"run{seed}"}}


def test_seeds_and_runtime_settings_do_not_make_variants_but_a_model_setting_does():
    same = [_cfg(0), _cfg(1), {**_cfg(2), "train": {**_cfg(2)["train"], "num_threads": 2}}]
    assert config_differences(same) == {} and variant_labels(same) == ["", "", ""]
    mixed = [_cfg(0), _cfg(1), _cfg(2, world_model="none")]
    assert config_differences(mixed) == {"model.world_model": ["rgbd_dynamics", "rgbd_dynamics", "none"]}
    assert variant_labels(mixed) == ["model.world_model=rgbd_dynamics"] * 2 + ["model.world_model=none"]
    # a setting an older run's config lacks (added to the config since) is not a difference
    older = {k: v for k, v in _cfg(3).items()}
    older["model"] = {"world_model": "rgbd_dynamics"}
    assert config_differences([_cfg(0), older]) == {}
    with pytest.raises(ValueError, match=r"differ in model.world_model .*none in r2\).*one variant at a time"):
        check_one_variant(mixed, ["r0", "r1", "r2"], "dp4 on adroit/door")
    check_one_variant(same, ["r0", "r1", "r2"], "dp4 on adroit/door")  # no error


def _run_dir(root: Path, name: str, cfg: dict, rate: float) -> str:
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "evals.jsonl").write_text(json.dumps({"step": 2000, "success_rate": rate}) + "\n")
    return str(d)


def test_summarize_runs_gives_an_ablation_its_own_row(tmp_path):
    runs = [_run_dir(tmp_path, "s0", _cfg(0), 0.4), _run_dir(tmp_path, "s1", _cfg(1), 0.6),
            _run_dir(tmp_path, "ablation", _cfg(0, world_model="none"), 0.2)]
    result = summarize_runs(runs, best_k=1)
    rows = {g["variant"]: g for g in result["groups"]}
    assert set(rows) == {"model.world_model=rgbd_dynamics", "model.world_model=none"}
    assert rows["model.world_model=rgbd_dynamics"]["final_mean"] == pytest.approx(0.5)
    assert rows["model.world_model=none"]["seeds"] == [0]
    assert "| dp4 | adroit/door | model.world_model=none | 1 | 20.0" in results_table(result)
    uniform = summarize_runs(runs[:2], best_k=1)  # no variant column when the runs agree
    assert uniform["groups"][0]["variant"] == "" and "variant" not in results_table(uniform)


def test_viewshift_table_splits_variants_by_their_run_configs(tmp_path):
    from recipes.viewshift_eval import group_runs, markdown

    dirs = [_run_dir(tmp_path, n, c, 0.0) for n, c in (("s0", _cfg(0)), ("s1", _cfg(1)),
                                                        ("ab", _cfg(0, world_model="none")))]
    records = [{"run_dir": d, "agent": "dp4", "task": "adroit/door", "seed": s, "success": {"0": v}}
               for d, s, v in zip(dirs, (0, 1, 0), (1.0, 0.5, 0.0))]
    groups = group_runs(records, (0.0,))
    assert sorted((g["variant"], g["seeds"]) for g in groups) == [("model.world_model=none", 1),
                                                                  ("model.world_model=rgbd_dynamics", 2)]
    assert "| dp4 [model.world_model=none] | adroit/door | 1 | 0.00 ± 0.00 |" in markdown(records, groups, (0.0,), 2)
