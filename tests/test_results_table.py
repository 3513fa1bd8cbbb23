"""recipes/results_table.py: the table and the plot show each metric on its own scale (only success rates are
percentages), and the best-K column says how many evaluations were averaged."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

from results_table import main as results_main

TASK = "metaworld/reach-v3"


def _run(root: Path, name: str, seed: int, evals: list[dict]) -> str:
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"agent": "dp3", "task": TASK, "train": {"seed": seed}}))
    (d / "evals.jsonl").write_text("".join(json.dumps({"step": 10 * (i + 1), **e}) + "\n" for i, e in enumerate(evals)))
    return str(d)


@pytest.fixture
def plotted(monkeypatch):
    """What plot_groups drew: the y label, the y limits and the bar heights of its figure."""
    from matplotlib.figure import Figure

    seen = {}

    def savefig(fig, *args, **kwargs):
        ax = fig.axes[0]
        seen.update(ylabel=ax.get_ylabel(), ylim=ax.get_ylim(), bars=[p.get_height() for p in ax.patches])

    monkeypatch.setattr(Figure, "savefig", savefig)
    return seen


def test_seconds_per_episode_is_plotted_and_tabled_in_seconds_not_percent(tmp_path, capsys, plotted):
    runs = [_run(tmp_path, f"s{s}", s, [{"success_rate": 0.5, "seconds_per_episode": 19.2 + s}]) for s in (0, 1)]
    results_main([*runs, "--metric", "seconds_per_episode", "--plot", str(tmp_path / "bars.png")])
    out = capsys.readouterr().out
    assert "final seconds_per_episode (s)" in out and "19.7 ± 0.7" in out and "(%)" not in out
    assert plotted["ylabel"] == "final seconds_per_episode (s)" and plotted["bars"] == [pytest.approx(19.7)]
    assert plotted["ylim"][1] < 30  # matplotlib's own scale, not the 0-105 of a percentage


def test_success_stays_in_percent(tmp_path, capsys, plotted):
    runs = [_run(tmp_path, "s0", 0, [{"success_rate": 0.25}, {"success_rate": 0.75}])]
    results_main([*runs, "--best_k", "2", "--plot", str(tmp_path / "bars.png")])
    out = capsys.readouterr().out
    assert "final success_rate (%)" in out and "| mean of best 2 (%) |" in out and "75.0 ± 0.0" in out
    assert plotted["ylabel"] == "final success_rate (%)" and plotted["ylim"] == (0, 105)
    assert plotted["bars"] == [pytest.approx(75.0)]


def test_best_k_header_says_what_was_averaged(tmp_path, capsys):
    one = [_run(tmp_path, "one", 0, [{"success_rate": 0.4}])]
    results_main([*one, "--best_k", "3"])
    assert "mean of best 1 (of 3 asked; runs with fewer evaluations average all they have) (%)" in (
        capsys.readouterr().out)
    mixed = [*one, _run(tmp_path, "four", 1, [{"success_rate": r} for r in (0.1, 0.2, 0.3, 0.4)])]
    results_main([*mixed, "--best_k", "3"])
    assert "mean of best 1-3 (of 3 asked;" in capsys.readouterr().out
