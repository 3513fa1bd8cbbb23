"""Results table over finished runs: final and best-K success per (agent, task) across seeds, with wall time.

    python recipes/results_table.py runs/dp3/metaworld_*/seed* --best_k 3 --out_dir runs/tables/dp3_metaworld
    python recipes/results_table.py runs/dp3/metaworld_*/seed* runs/dp/metaworld_*/seed* --metric success_rate_any

Reads each run dir's ``evals.jsonl``, ``config.json`` and ``run_summary.json`` (``agents.evaluation.summarize_runs``)
and prints the Markdown table; with ``--out_dir`` also writes ``results.json`` / ``results.md`` there.
``success_rate`` is success at an episode's last step; ``success_rate_any`` at any step (DP3's MetaWorld count).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.evaluation import results_table, summarize_runs  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", help="run dirs (each with evals.jsonl and config.json)")
    ap.add_argument("--best_k", type=int, default=3, help="mean of the best K evaluations per run")
    ap.add_argument("--metric", default="success_rate", help="evals.jsonl field: success_rate | success_rate_any")
    ap.add_argument("--out_dir", default=None, help="also write results.json / results.md here")
    args = ap.parse_args(argv)
    missing = [d for d in args.run_dirs if not (Path(d) / "evals.jsonl").exists()]
    if missing:
        raise SystemExit(f"error: no evals.jsonl in {missing} (unfinished or not a run dir)")
    result = summarize_runs(sorted(args.run_dirs), out_dir=args.out_dir, best_k=args.best_k, metric=args.metric)
    print(results_table(result))
    return result


if __name__ == "__main__":
    main()
