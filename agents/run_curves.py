"""``<run_dir>/curves.png``: one run's training losses and success against step, redrawn at every evaluation.

A user opening a run dir mid-run (or after it) sees at a glance whether the losses still fall and where success
stands, without wandb: top, success per evaluation (the configured definition, success at any step and at the last
step of the episode); bottom, every ``train/loss*`` entry of ``metrics.jsonl`` (diffusion and world-model terms,
running mean, log scale). Comparing runs is ``recipes/learning_curves.py``.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["read_metric_curves", "running_mean", "save_run_curves"]


def read_metric_curves(run_dir: str | Path, prefix: str = "train/loss") -> dict[str, tuple[list[int], list[float]]]:
    """``{key: (steps, values)}`` of every ``metrics.jsonl`` entry whose key starts with ``prefix``.

    Lines torn by a killed process are skipped; a step logged twice (a resumed run replays from its checkpoint)
    keeps its latest value.
    """
    path = Path(run_dir) / "metrics.jsonl"
    curves: dict[str, dict[int, float]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if not isinstance(rec, dict) or "step" not in rec:
                continue
            for key, value in rec.items():
                if key.startswith(prefix) and isinstance(value, (int, float)):
                    curves.setdefault(key, {})[int(rec["step"])] = float(value)
    return {k: (sorted(v), [v[s] for s in sorted(v)]) for k, v in sorted(curves.items())}


def running_mean(values: Sequence[float], width: int = 5) -> list[float]:
    """Mean over the last ``width`` values at each position (fewer at the start)."""
    return [sum(values[max(0, i - width + 1): i + 1]) / len(values[max(0, i - width + 1): i + 1])
            for i in range(len(values))]


def save_run_curves(run_dir: str | Path, evals: Sequence[Mapping[str, Any]], title: str = "") -> Path:
    """Draw ``<run_dir>/curves.png`` from ``metrics.jsonl`` and ``evals`` (records with ``step`` and the rates)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.figures import save_figure

    run_dir = Path(run_dir)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.0, 5.2), dpi=110, sharex=True,
                                      gridspec_kw={"height_ratios": [1, 1]})
    steps = [int(e["step"]) for e in evals]
    styles = (("success_rate", "-o", "success"), ("success_rate_any", "--", "at any step"),
              ("success_rate_last_step", ":", "at the last step"))
    for key, style, label in styles:
        values = [100 * float(e[key]) for e in evals if key in e]
        if len(values) == len(steps) and values:
            top.plot(steps, values, style, ms=4, label=label)
    top.set_ylim(-3, 103)
    top.set_ylabel("success (%)")
    top.grid(alpha=0.3)
    top.legend(frameon=False, fontsize=8)
    top.set_title(title or run_dir.name, fontsize=9)
    losses = read_metric_curves(run_dir)
    for key, (loss_steps, values) in losses.items():
        if key == "train/loss" and len(losses) > 1:
            continue  # the total is the sum of the drawn terms
        points = [(s, v) for s, v in zip(loss_steps, values) if v > 0]  # log scale: a term still off (0) is skipped
        if points:
            bottom.plot([s for s, _ in points], running_mean([v for _, v in points]), lw=1,
                        label=key.removeprefix("train/"))
    bottom.set_yscale("log")
    bottom.set_ylabel("training loss (running mean)")
    bottom.set_xlabel("training step")
    bottom.grid(alpha=0.3)
    if bottom.lines:
        bottom.legend(frameon=False, fontsize=7)
    return save_figure(fig, run_dir / "curves.png")
