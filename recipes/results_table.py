"""Results table over finished runs: final and best-K success per (agent, task) across seeds, with wall time.

    python recipes/results_table.py runs/dp3/metaworld_*/seed* --best_k 3 --out_dir runs/tables/dp3_metaworld
    python recipes/results_table.py runs/dp3/metaworld_*/seed* runs/dp/metaworld_*/seed* --metric success_rate_any
    python recipes/results_table.py runs/dp3/metaworld_*/seed* runs/dp/metaworld_*/seed* --plot docs/results/mw.png
    python recipes/results_table.py runs/dp4_ablation/*/seed* --group_by agent task model.world_model --metric return_mean

Reads each run dir's ``evals.jsonl``, ``config.json`` and ``run_summary.json`` (``agents.evaluation.summarize_runs``)
and prints the Markdown table; with ``--out_dir`` also writes ``results.json`` / ``results.md`` there, and with
``--plot`` a bar chart (one group of bars per task, one bar per agent: mean over seeds, sample std as error bar,
each seed's value as a dot).
``success_rate`` is success at an episode's last step; ``success_rate_any`` at any step (DP3's MetaWorld count).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.evaluation import metric_scale, results_table, summarize_runs
from agents.run_variants import row_name


def plot_groups(result: dict, path: str | Path) -> Path:
    """Bar chart of ``summarize_runs`` groups: x = task, one bar per agent (the final metric, mean +- std over
    seeds), on the metric's own scale (``metric_scale``: success in percent up to 100, seconds in s, ...)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from common.figures import save_figure

    groups = result["groups"]
    factor, unit = metric_scale(result["metric"])
    tasks = sorted({g["task"] for g in groups})
    agents = sorted({row_name(g) for g in groups})
    width = 0.8 / len(agents)
    fig, ax = plt.subplots(figsize=(1.6 + 1.6 * len(tasks), 3.4), dpi=120)
    for i, agent in enumerate(agents):
        for j, task in enumerate(tasks):
            g = next((g for g in groups if row_name(g) == agent and g["task"] == task), None)
            if g is None:
                continue
            x = j + (i - (len(agents) - 1) / 2) * width
            ax.bar(x, factor * g["final_mean"], width * 0.9,
                   yerr=factor * g["final_std"] if len(g["seeds"]) > 1 else None,
                   capsize=3, color=f"C{i}", label=agent if j == 0 else None)
            vals = factor * np.asarray(g["per_seed_final"])
            ax.scatter(np.full(len(vals), x), vals, s=10, color="black", zorder=3)
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels([t.split("/")[-1] for t in tasks])
    ax.set_ylabel(f"final {result['metric']}" + (f" ({unit})" if unit else ""))
    if unit == "%":
        ax.set_ylim(0, 105)
    ax.legend(frameon=False, fontsize=8)
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", help="run dirs (each with evals.jsonl and config.json)")
    ap.add_argument("--best_k", type=int, default=3, help="mean of the best K evaluations per run")
    ap.add_argument("--metric", default="success_rate",
                    help="evals.jsonl field: success_rate | success_rate_any | return_mean | seconds_per_episode")
    ap.add_argument("--group_by", nargs="+", default=["agent", "task"],
                    help="config keys (dotted) that define a row, e.g. agent task model.world_model")
    ap.add_argument("--out_dir", default=None, help="also write results.json / results.md here")
    ap.add_argument("--plot", default=None, help="also save a bar chart (PNG) of the final metric per task/agent")
    args = ap.parse_args(argv)
    if args.plot and not {"agent", "task"} <= set(args.group_by):
        raise SystemExit(f"error: --plot draws one bar per agent and task; --group_by {' '.join(args.group_by)} "
                         "must include both")
    missing = [d for d in args.run_dirs if not (Path(d) / "evals.jsonl").exists()]
    if missing:
        raise SystemExit(f"error: no evals.jsonl in {missing} (unfinished or not a run dir)")
    result = summarize_runs(sorted(args.run_dirs), out_dir=args.out_dir, best_k=args.best_k, metric=args.metric,
                            group_keys=args.group_by)
    print(results_table(result))
    if args.plot:
        print(f"[rl4d] plot: {plot_groups(result, args.plot)}")
    return result


if __name__ == "__main__":
    main()
