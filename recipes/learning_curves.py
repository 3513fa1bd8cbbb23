"""Learning curves of finished (or running) runs: success against training step, with the training loss beside it.

    python recipes/learning_curves.py runs/val/dp3_hammer*/ runs/val/dp4_hammer*/ --out docs/results/curves.png
    python recipes/learning_curves.py runs/dp4/adroit_*/seed0 --loss train/loss_diffusion --label agent task

One column per task; top row: final-step success (solid) and any-step success (dashed) of every evaluation in
``evals.jsonl``, with a binomial 95 % interval (Wilson) around the final-step rate, so a reader sees how noisy one
20-episode evaluation is; bottom row: the logged training loss (``metrics.jsonl``, a running mean). Lines are
labelled by config keys (``--label``, default ``agent``) so curves of two agents, or of two settings of one agent,
can be told apart. Prints the numbers it plotted as a Markdown table too.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.evaluation import _dotted, _read_evals
from agents.run_curves import read_metric_curves, running_mean
from agents.run_variants import read_run_config


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (a 95 % band for ``z=1.96``); ``(0, 1)`` when ``n`` is 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def read_run(run_dir: Path, loss_key: str, label_keys: list[str]) -> dict:
    """Evaluations, the loss curve and a label of one run dir."""
    cfg = read_run_config(run_dir)
    evals = _read_evals(run_dir)
    loss_steps, losses = read_metric_curves(run_dir, prefix=loss_key).get(loss_key, ([], []))
    label = " ".join(str(_dotted(cfg, k)) for k in label_keys)
    return {"run_dir": str(run_dir), "task": cfg.get("task", "?"), "label": label, "evals": evals,
            "loss_steps": loss_steps, "losses": losses, "config": cfg}


def plot(runs: list[dict], path: Path, loss_key: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.figures import save_figure

    tasks = sorted({r["task"] for r in runs})
    labels = sorted({r["label"] for r in runs})
    colour = {lab: f"C{i}" for i, lab in enumerate(labels)}
    legend_below = len(labels) > 3  # many runs: the legend goes under the plots, where it hides no curve
    legend_height = 0.16 * len(labels) + 0.1 if legend_below else 0.0  # inches
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.2 * len(tasks), 5.6 + legend_height), dpi=120, squeeze=False,
                             sharex="col", gridspec_kw={"height_ratios": [2, 1]})
    for j, task in enumerate(tasks):
        top, bottom = axes[0, j], axes[1, j]
        for r in (r for r in runs if r["task"] == task):
            steps = [e["step"] for e in r["evals"]]
            final = [100 * e["success_rate"] for e in r["evals"]]
            any_ = [100 * e.get("success_rate_any", float("nan")) for e in r["evals"]]
            bands = [wilson(round(e["success_rate"] * e["episodes"]), e["episodes"]) for e in r["evals"]]
            c = colour[r["label"]]
            top.plot(steps, final, "-o", color=c, ms=3, label=r["label"])
            top.plot(steps, any_, "--", color=c, alpha=0.6)
            top.fill_between(steps, [100 * b[0] for b in bands], [100 * b[1] for b in bands], color=c, alpha=0.12)
            if r["losses"]:
                bottom.plot(r["loss_steps"], running_mean(r["losses"]), color=c, lw=1)
        top.set_title(task)
        top.set_ylim(-2, 102)
        top.set_ylabel("success (%): solid final step, dashed any step", fontsize=8)
        top.grid(alpha=0.3)
        bottom.set_yscale("log")
        bottom.set_ylabel(loss_key.split("/")[-1])
        bottom.set_xlabel("training step")
        bottom.grid(alpha=0.3)
    handles = {}  # one entry per run label, whichever task column drew it
    for ax in axes[0]:
        for handle, name in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(name, handle)
    if not legend_below:
        axes[0, 0].legend(list(handles.values()), list(handles), frameon=False, fontsize=7)
        return save_figure(fig, path)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=1, frameon=False, fontsize=7)
    return save_figure(fig, path, rect=(0, legend_height / fig.get_figheight(), 1, 1))


def table(runs: list[dict]) -> str:
    lines = ["| run | task | step | final (%) | 95 % interval | any (%) | episodes |", "|---|---|---|---|---|---|---|"]
    for r in runs:
        for e in r["evals"]:
            lo, hi = wilson(round(e["success_rate"] * e["episodes"]), e["episodes"])
            lines.append(f"| {r['label']} | {r['task']} | {e['step']} | {100 * e['success_rate']:.0f} | "
                         f"{100 * lo:.0f}-{100 * hi:.0f} | {100 * e.get('success_rate_any', float('nan')):.0f} | "
                         f"{e['episodes']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", help="run dirs with config.json and evals.jsonl")
    ap.add_argument("--out", default=None, help="PNG to write (none: print the table only)")
    ap.add_argument("--loss", default="train/loss_diffusion", help="metrics.jsonl key drawn in the bottom row")
    ap.add_argument("--label", nargs="+", default=["agent"], help="config keys (dotted) naming each curve")
    ap.add_argument("--names", nargs="+", default=None,
                    help="free-text curve names, one per run dir (instead of --label)")
    args = ap.parse_args(argv)
    dirs = [Path(d) for d in args.run_dirs]
    missing = [str(d) for d in dirs if not (d / "evals.jsonl").exists() or not (d / "config.json").exists()]
    if missing:
        raise SystemExit(f"error: no evals.jsonl / config.json in {missing} (not a run dir, or no evaluation yet)")
    if args.names is not None and len(args.names) != len(dirs):
        raise SystemExit(f"error: --names gives {len(args.names)} names for {len(dirs)} run dirs")
    runs = [read_run(d, args.loss, args.label) for d in dirs]
    if args.names is not None:
        for run, name in zip(runs, args.names):
            run["label"] = name
    else:
        unknown = [k for k in args.label if all(_dotted(r["config"], k) is None for r in runs)]
        if unknown:
            raise SystemExit(f"error: --label {unknown} is in no run's config.json (dotted config keys, e.g. agent, "
                             "model.world_model; free-text names go to --names)")
    print(table(runs))
    if args.out:
        print(f"[rl4d] curves: {plot(runs, Path(args.out), args.loss)}")
    return runs


if __name__ == "__main__":
    main()
