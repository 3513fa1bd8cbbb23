"""Run a wandb-format sweep file locally (offline), or hand it to ``wandb sweep``.

    python recipes/sweep.py recipes/sweeps/example_sweep.yaml --dry-run
    python recipes/sweep.py recipes/sweeps/example_sweep.yaml --recipe recipes/dp_metaworld.py -- --wandb.mode disabled
    python recipes/sweep.py recipes/sweeps/dp3_metaworld_table.yaml --run-dir-flag ''   # recipes' own run dirs
    python recipes/sweep.py sweep.yaml --method random --count 8 --seed 0
    python recipes/sweep.py sweep.yaml --wandb            # `wandb sweep sweep.yaml` (needs network for online)

Each run is a subprocess ``python RECIPE --key value ... --run_dir RUNS/<sweep>/<index>`` in the order of the
expansion. Supported parameter specs: ``value``, ``values`` (grid and random), and for random search
``distribution: uniform | int_uniform | log_uniform_values | q_uniform | categorical`` with ``min``/``max``
(``q`` for q_uniform). Grid expands the cartesian product in the file's key order (last key varies fastest);
random draws ``--count`` configs from ``random.Random(seed)``, so the same seed gives the same runs.
"""
from __future__ import annotations

import argparse
import itertools
import math
import random
import shlex
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["expand_sweep", "load_sweep", "main", "run_commands"]

_DISTRIBUTIONS = ("uniform", "int_uniform", "log_uniform_values", "q_uniform", "categorical")


def load_sweep(path: str | Path) -> dict[str, Any]:
    """Read and validate a sweep YAML; raises ValueError naming the bad parameter."""
    import yaml

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no sweep file at {path}")
    spec = yaml.safe_load(path.read_text()) or {}
    if not isinstance(spec.get("parameters"), Mapping) or not spec["parameters"]:
        raise ValueError(f"{path}: a sweep needs a non-empty 'parameters' mapping")
    method = spec.setdefault("method", "grid")
    if method not in ("grid", "random"):
        raise ValueError(f"{path}: method must be 'grid' or 'random' (bayes needs wandb's server), got {method!r}")
    for name, p in spec["parameters"].items():
        if not isinstance(p, Mapping):
            raise ValueError(f"parameter {name!r}: expected a mapping like {{values: [...]}}, got {p!r}")
        if "value" in p or "values" in p:
            if "values" in p and (not isinstance(p["values"], list) or not p["values"]):
                raise ValueError(f"parameter {name!r}: 'values' must be a non-empty list")
            continue
        dist = p.get("distribution")
        if dist not in _DISTRIBUTIONS:
            raise ValueError(f"parameter {name!r}: needs 'value', 'values' or a distribution in {_DISTRIBUTIONS}")
        if "min" not in p or "max" not in p or p["min"] > p["max"]:
            raise ValueError(f"parameter {name!r}: distribution {dist!r} needs min <= max")
    return spec


def _grid_values(name: str, p: Mapping[str, Any]) -> list[Any]:
    if "value" in p:
        return [p["value"]]
    if "values" in p:
        return list(p["values"])
    raise ValueError(f"grid search cannot expand parameter {name!r} (distribution {p.get('distribution')!r}); "
                     "use values: [...] or method: random")


def _draw(p: Mapping[str, Any], rng: random.Random) -> Any:
    if "value" in p:
        return p["value"]
    if "values" in p:
        return rng.choice(p["values"])
    dist, lo, hi = p["distribution"], p["min"], p["max"]
    if dist == "uniform":
        return rng.uniform(lo, hi)
    if dist == "int_uniform":
        return rng.randint(int(lo), int(hi))
    if dist == "log_uniform_values":
        return math.exp(rng.uniform(math.log(lo), math.log(hi)))
    if dist == "q_uniform":
        q = p.get("q", 1)
        return round(rng.uniform(lo, hi) / q) * q
    raise ValueError(f"cannot draw from {dist!r}")  # categorical without values is rejected by load_sweep


def expand_sweep(spec: Mapping[str, Any], count: int | None = None, seed: int = 0,
                 method: str | None = None) -> list[dict[str, Any]]:
    """The list of run overrides ``{"train.lr": 1e-4, ...}`` a sweep describes.

    grid: the cartesian product (``count`` caps it). random: ``count`` draws (default 10) with ``seed``.
    """
    params = spec["parameters"]
    method = method or spec.get("method", "grid")
    if method == "grid":
        names = list(params)
        runs = [dict(zip(names, combo)) for combo in itertools.product(*(_grid_values(n, params[n]) for n in names))]
        return runs[:count] if count is not None else runs
    if method == "random":
        rng = random.Random(seed)
        return [{n: _draw(p, rng) for n, p in params.items()} for _ in range(count if count is not None else 10)]
    raise ValueError(f"method must be 'grid' or 'random', got {method!r}")


def to_args(overrides: Mapping[str, Any]) -> list[str]:
    """``{"train.lr": 1e-4, "wandb.tags": ["a", "b"]}`` -> ``["--train.lr", "0.0001", "--wandb.tags", "a", "b"]``."""
    args: list[str] = []
    for key, value in overrides.items():
        args.append(f"--{key}")
        values = value if isinstance(value, (list, tuple)) else [value]
        args.extend("None" if v is None else str(v) for v in values)
    return args


def run_commands(runs: list[dict[str, Any]], recipe: str, runs_dir: Path | None, run_dir_flag: str | None,
                 extra: list[str]) -> list[list[str]]:
    cmds = []
    for i, overrides in enumerate(runs):
        cmd = [sys.executable, recipe, *to_args(overrides)]
        if run_dir_flag and runs_dir is not None:
            cmd += [f"--{run_dir_flag}", str(runs_dir / f"{i:03d}")]
        cmds.append(cmd + list(extra))
    return cmds


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep", help="sweep YAML (wandb format)")
    ap.add_argument("--recipe", help="script to run (default: the file's 'program')")
    ap.add_argument("--method", choices=("grid", "random"), help="override the file's method")
    ap.add_argument("--count", type=int, help="random: number of runs (default 10); grid: cap")
    ap.add_argument("--seed", type=int, default=0, help="random search seed")
    ap.add_argument("--runs-dir", default="runs/sweeps", help="parent of the per-run dirs")
    ap.add_argument("--run-dir-flag", default="run_dir", help="recipe flag that takes the run dir ('' = none)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--keep-going", action="store_true", help="continue after a failed run")
    ap.add_argument("--wandb", action="store_true", help="register the sweep with `wandb sweep` instead")
    args = ap.parse_args(argv)

    spec = load_sweep(args.sweep)
    if args.wandb:
        cmd = ["wandb", "sweep", args.sweep]
        print(shlex.join(cmd))
        return 0 if args.dry_run else subprocess.call(cmd)
    recipe = args.recipe or spec.get("program")
    if not recipe:
        raise SystemExit("error: no recipe: pass --recipe or set 'program' in the sweep file")
    runs = expand_sweep(spec, count=args.count, seed=args.seed, method=args.method)
    runs_dir = Path(args.runs_dir) / Path(args.sweep).stem
    cmds = run_commands(runs, recipe, runs_dir, args.run_dir_flag or None, extra)
    failures = 0
    for i, cmd in enumerate(cmds):
        print(f"[sweep {i + 1}/{len(cmds)}] {shlex.join(cmd)}", flush=True)
        if args.dry_run:
            continue
        rc = subprocess.call(cmd)
        if rc != 0:
            failures += 1
            print(f"[sweep] run {i} failed with exit status {rc}", file=sys.stderr, flush=True)
            if not args.keep_going:
                return rc
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
