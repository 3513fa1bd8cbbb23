"""recipes/learning_curves.py: Wilson intervals, reading run dirs (torn metrics lines), the table and the PNG."""

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("learning_curves", REPO / "recipes" / "learning_curves.py")
curves = importlib.util.module_from_spec(spec)
spec.loader.exec_module(curves)


def _run_dir(root: Path, agent: str, rates: list[float]) -> Path:
    rd = root / agent
    rd.mkdir()
    (rd / "config.json").write_text(json.dumps({"agent": agent, "task": "adroit/hammer", "train": {"seed": 0}}))
    evals = [{"step": 1000 * (i + 1), "success_rate": r, "success_rate_any": min(1.0, r + 0.1), "episodes": 20}
             for i, r in enumerate(rates)]
    (rd / "evals.jsonl").write_text("".join(json.dumps(e) + "\n" for e in evals))
    losses = [json.dumps({"step": 50 * k, "train/loss_diffusion": 1.0 / k}) for k in range(1, 40)]
    (rd / "metrics.jsonl").write_text("\n".join(losses) + '\n{"step": 2000, "train/lo')  # torn last line
    return rd


def test_wilson_interval_brackets_the_rate_and_narrows_with_n():
    lo, hi = curves.wilson(10, 20)
    assert lo < 0.5 < hi and 0.25 < lo and hi < 0.75
    lo2, hi2 = curves.wilson(100, 200)
    assert hi2 - lo2 < hi - lo
    assert curves.wilson(0, 20)[0] == 0.0 and curves.wilson(20, 20)[1] == 1.0


def test_curves_table_and_png(tmp_path, capsys):
    dirs = [_run_dir(tmp_path, "dp3", [0.0, 0.5]), _run_dir(tmp_path, "dp4", [0.1, 0.9])]
    out = tmp_path / "curves.png"
    runs = curves.main([str(d) for d in dirs] + ["--out", str(out)])
    assert [len(r["evals"]) for r in runs] == [2, 2] and len(runs[0]["losses"]) == 39
    text = capsys.readouterr().out
    assert "| dp4 | adroit/hammer | 2000 | 90 |" in text
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"\x89PNG"


def test_a_dir_without_evaluations_is_one_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no evals.jsonl"):
        curves.main([str(tmp_path)])


def test_names_and_unknown_label_keys(tmp_path, capsys):
    a, b = _run_dir(tmp_path, "dp3", [0.2, 0.5]), _run_dir(tmp_path, "dp4", [0.3, 0.4])
    runs = curves.main([str(a), str(b), "--names", "DP3 long", "DP4 long"])
    assert [r["label"] for r in runs] == ["DP3 long", "DP4 long"]
    assert "| DP3 long |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="2 names for 1 run dirs"):
        curves.main([str(a), "--names", "x", "y"])
    with pytest.raises(SystemExit, match="in no run's config.json"):
        curves.main([str(a), "--label", "DP3 long"])
