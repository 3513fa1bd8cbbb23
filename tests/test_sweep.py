"""Sweep expansion (grid = product of values, random reproducible) and the local runner."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

from sweep import expand_sweep, load_sweep, main, to_args

EXAMPLE = ROOT / "recipes" / "sweeps" / "example_sweep.yaml"


def _write(tmp_path, text):
    p = tmp_path / "s.yaml"
    p.write_text(text)
    return p


def test_example_grid_count_is_product_of_values():
    spec = load_sweep(EXAMPLE)
    runs = expand_sweep(spec)
    assert len(runs) == 2 * 3  # train.lr x train.seed; constants add nothing
    assert len({tuple(sorted(r.items())) for r in runs}) == 6
    assert all(r["train.weight_decay"] == 1e-6 and r["preset"] == "quick" for r in runs)
    assert runs[0] == {"preset": "quick", "train.lr": 1e-4, "train.seed": 0, "train.weight_decay": 1e-6}


def test_random_is_reproducible_and_respects_bounds(tmp_path):
    spec = load_sweep(_write(tmp_path, """
method: random
parameters:
  train.lr: {distribution: log_uniform_values, min: 1.0e-5, max: 1.0e-3}
  train.warmup_steps: {distribution: int_uniform, min: 0, max: 50}
  train.batch_size: {values: [32, 64]}
"""))
    a, b = expand_sweep(spec, count=7, seed=3), expand_sweep(spec, count=7, seed=3)
    c = expand_sweep(spec, count=7, seed=4)
    assert a == b and a != c and len(a) == 7
    assert all(1e-5 <= r["train.lr"] <= 1e-3 and 0 <= r["train.warmup_steps"] <= 50 for r in a)
    assert all(isinstance(r["train.warmup_steps"], int) and r["train.batch_size"] in (32, 64) for r in a)


@pytest.mark.parametrize("text, match", [
    ("method: bayes\nparameters: {a: {value: 1}}", "grid' or 'random"),
    ("parameters: {}", "non-empty 'parameters'"),
    ("parameters: {a: {distribution: uniform, min: 2, max: 1}}", "min <= max"),
    ("parameters: {a: {values: []}}", "non-empty list"),
    ("parameters: {a: 3}", "expected a mapping"),
])
def test_bad_sweep_files_are_clear_errors(tmp_path, text, match):
    with pytest.raises(ValueError, match=match):
        load_sweep(_write(tmp_path, text))


def test_grid_refuses_distributions(tmp_path):
    spec = load_sweep(_write(tmp_path, "parameters: {a: {distribution: uniform, min: 0, max: 1}}"))
    with pytest.raises(ValueError, match="grid search cannot expand"):
        expand_sweep(spec)


def test_to_args_lists_and_none():
    assert to_args({"train.betas": [0.9, 0.99], "train.grad_clip": None}) == [
        "--train.betas", "0.9", "0.99", "--train.grad_clip", "None"]


def test_dry_run_prints_and_runner_passes_overrides(tmp_path, capsys):
    recipe = tmp_path / "recipe.py"
    recipe.write_text("import json, sys, pathlib\n"
                      "a = sys.argv[1:]\n"
                      "d = pathlib.Path(a[a.index('--run_dir') + 1]); d.mkdir(parents=True)\n"
                      "(d / 'argv.json').write_text(json.dumps(a))\n")
    sweep = _write(tmp_path, "parameters:\n  train.lr: {values: [0.1, 0.2]}\n  train.seed: {value: 5}\n")
    assert main([str(sweep), "--recipe", str(recipe), "--dry-run", "--runs-dir", str(tmp_path / "runs")]) == 0
    out = capsys.readouterr().out
    assert out.count("[sweep ") == 2 and "--train.lr 0.1" in out and not (tmp_path / "runs").exists()
    assert main([str(sweep), "--recipe", str(recipe), "--runs-dir", str(tmp_path / "runs"), "--",
                 "--wandb.mode", "disabled"]) == 0
    argvs = [json.loads(p.read_text()) for p in sorted((tmp_path / "runs" / "s").glob("*/argv.json"))]
    assert [a[:4] for a in argvs] == [["--train.lr", "0.1", "--train.seed", "5"],
                                      ["--train.lr", "0.2", "--train.seed", "5"]]
    assert all(a[-2:] == ["--wandb.mode", "disabled"] for a in argvs)


@pytest.mark.slow
def test_sweep_overrides_reach_a_real_recipe_cli(tmp_path):
    """The emitted flags parse with parse_config (the toy recipe trains 3 steps per run)."""
    sweep = _write(tmp_path, "parameters:\n  train.lr: {values: [0.01, 0.02]}\n  train.steps: {value: 3}\n"
                             "  train.warmup_steps: {value: 0}\n")
    rc = subprocess.call([sys.executable, str(ROOT / "recipes" / "sweep.py"), str(sweep), "--recipe",
                          str(ROOT / "tests" / "_training_toys.py"), "--runs-dir", str(tmp_path / "runs"), "--",
                          "--train.progress_bar", "False"], stdout=subprocess.DEVNULL)
    assert rc == 0
    cfgs = [json.loads(p.read_text()) for p in sorted((tmp_path / "runs" / "s").glob("*/config.json"))]
    assert [c["train"]["lr"] for c in cfgs] == [0.01, 0.02] and all(c["train"]["steps"] == 3 for c in cfgs)


@pytest.mark.parametrize("sweep_file", sorted((ROOT / "recipes" / "sweeps").glob("*.yaml")), ids=lambda p: p.stem)
def test_shipped_sweeps_name_a_real_recipe_and_valid_flags(sweep_file, monkeypatch):
    """Every run a shipped sweep expands to parses with its program's config (no training is started)."""
    import importlib

    spec = load_sweep(sweep_file)
    program = ROOT / spec["program"]
    assert program.exists(), f"{sweep_file.name}: program {spec['program']} does not exist"
    module = importlib.import_module(f"recipes.{program.stem}")
    monkeypatch.setattr("agents.imitation.run_imitation", lambda cfg, *args, **kwargs: cfg)
    for overrides in expand_sweep(spec):
        cfg = module.main(to_args(overrides))
        assert cfg.train.seed == overrides.get("train.seed", cfg.train.seed)
        if "task" in overrides:
            assert cfg.task.endswith(overrides["task"])
