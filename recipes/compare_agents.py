"""Is agent A better than agent B? Success difference per task with a bootstrap interval over seeds x episodes.

    python recipes/compare_agents.py runs/dp4/adroit_*/seed* runs/dp3/adroit_*/seed* --a dp4 --b dp3
    python recipes/compare_agents.py runs/dp*/adroit_hammer/seed* --a dp4 --b dp3 --key success_any --out_dir runs/tables/x
    python recipes/compare_agents.py --viewshift runs/viewshift/a runs/viewshift/b --a dp4 --b dp3   # re-evaluations

Reads each run's final evaluation (per-episode outcomes, ``agents.bootstrap``), groups runs by task, and prints one
row per task plus the mean over tasks: both agents' success, the difference in points, its bootstrap interval
(training seeds resampled per agent, evaluation episodes resampled jointly since both agents face the same
episode seeds) and the fraction of draws where A does not beat B. ``--out_dir`` also writes comparison.json/.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.bootstrap import compare_agents, comparison_table, final_episodes, viewshift_episodes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="*", help="run dirs of both agents (each with config.json and eval/)")
    ap.add_argument("--viewshift", nargs="+", default=[], metavar="DIR",
                    help="recipes/viewshift_eval.py output dirs: compare their re-evaluations instead of (or beside) "
                         "the runs' own final evaluations")
    ap.add_argument("--angle", type=float, default=0.0, help="with --viewshift: the camera shift to compare at")
    ap.add_argument("--a", required=True, help="agent name of A (config.json 'agent', e.g. dp4)")
    ap.add_argument("--b", required=True, help="agent name of B (e.g. dp3)")
    ap.add_argument("--key", default="success", choices=("success", "success_any"),
                    help="per-episode outcome: success at the last step, or at any step")
    ap.add_argument("--n_boot", type=int, default=10_000, help="bootstrap draws")
    ap.add_argument("--ci", type=float, default=0.95, help="interval coverage")
    ap.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    ap.add_argument("--out_dir", help="also write comparison.json and comparison.md here")
    args = ap.parse_args(argv)
    if not args.run_dirs and not args.viewshift:
        ap.error("give run dirs, or --viewshift DIR")
    try:
        runs = [final_episodes(rd, key=args.key) for rd in args.run_dirs]
        runs += [r for d in args.viewshift for r in viewshift_episodes(d, angle=args.angle, key=args.key)]
        rows = compare_agents(runs, args.a, args.b, n_boot=args.n_boot, ci=args.ci, seed=args.seed)
    except (FileNotFoundError, KeyError, ValueError) as err:
        print(f"compare_agents: {err}", file=sys.stderr)
        return 2
    if not rows:
        print(f"compare_agents: no runs of {args.a!r} or {args.b!r} among the {len(runs)} run dirs "
              f"(agents found: {sorted({r.agent for r in runs})})", file=sys.stderr)
        return 2
    table = comparison_table(rows, args.a, args.b)
    print(table)
    if args.out_dir:
        out = Path(args.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        record = {"a": args.a, "b": args.b, "key": args.key, "rows": rows, "runs": [r.run_dir for r in runs]}
        (out / "comparison.json").write_text(json.dumps(record, indent=2) + "\n")
        (out / "comparison.md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
