"""View-shift robustness: evaluate trained runs (DP, DP3, DP4, DiffuView...) with the camera orbited about the
vertical axis through the workspace centre, and write the success table and plot.

    python recipes/viewshift_eval.py --run_dirs runs/dp3/metaworld_button-press-v3/seed0 \
        runs/diffuview/metaworld_button-press-v3/seed0 --out_dir runs/viewshift/button-press
    python recipes/viewshift_eval.py --run_dirs RUN ... --angles 0 30 60 --episodes 10
    python recipes/viewshift_eval.py --merge runs/viewshift/a runs/viewshift/b --out_dir runs/viewshift/all

Each run is rebuilt from its run dir (``agents.restore.restore_policy``: config.json -> recipe -> agent, EMA
weights) and evaluated by ``agents.evaluation.Evaluator`` (a TorchRL Collector, receding-horizon execution) with
``EvalConfig(camera_shift_deg=angle)``; every agent meets the same episode seeds at every angle. Outputs in
``out_dir``: ``viewshift.json``, ``viewshift.md`` (per run and per agent/task mean +- std over seeds) and
``viewshift.png`` (success vs angle, one panel per task, one line per agent). ``--merge DIR ...`` combines the
``viewshift.json`` of earlier evaluations (same angles, episodes and seed) into one table and plot without
evaluating again, so agents evaluated at different times or on different machines land in one table.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch

from agents.run_variants import read_run_config, row_name, variant_labels


@dataclass
class ViewShiftConfig:
    run_dirs: tuple[str, ...] = ()
    """trained run dirs (each with config.json and checkpoints/)."""
    angles: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0, 60.0)
    """camera azimuth shifts in degrees."""
    episodes: int = 20
    n_envs: int = 1
    parallel: bool = False
    backend: Literal["local", "ray"] = "local"
    """``ray``: the episodes of each angle split over ``n_envs`` Ray workers (``pip install 'rl4d[ray]'``;
    docs/scaling.md), the same episodes as ``local``."""
    max_steps: int | None = None
    """episode length; None = each run's own eval.max_steps."""
    seed: int = 100_000
    """base seed of the evaluation episodes (the recipes' default, so angle 0 matches their final evaluation)."""
    which: str = "ema"
    """checkpoint weights: ema or model."""
    save_video: bool = False
    device: str = "auto"
    out_dir: str = "runs/viewshift"
    merge: tuple[str, ...] = ()
    """earlier out dirs (or their viewshift.json) to combine into one table instead of evaluating run_dirs."""

    def __post_init__(self) -> None:
        self.run_dirs = tuple(str(r) for r in self.run_dirs)
        self.merge = tuple(str(m) for m in self.merge)
        self.angles = tuple(float(a) for a in self.angles)
        if not self.run_dirs and not self.merge:
            raise ValueError("give at least one run dir: --run_dirs RUN [RUN ...] (or --merge OUT_DIR ...)")
        if self.run_dirs and self.merge:
            raise ValueError("--run_dirs evaluates, --merge combines earlier results: give one of them")
        if self.merge:
            evaluation_only = [f.name for f in fields(self) if f.name not in ("merge", "out_dir", "run_dirs")
                               and getattr(self, f.name) != f.default]
            if evaluation_only:
                raise ValueError(f"--merge takes angles, episodes and seed from the merged files and evaluates "
                                 f"nothing, so {', '.join('--' + n for n in evaluation_only)} would be ignored: "
                                 "drop them (or evaluate with --run_dirs)")
        if not self.angles:
            raise ValueError("give at least one angle: --angles 0 30 60")
        if self.which not in ("ema", "model"):
            raise ValueError(f"which must be 'ema' or 'model', got {self.which!r}")
        if self.episodes < 1 or self.n_envs < 1 or self.episodes % self.n_envs:
            raise ValueError(f"episodes ({self.episodes}) must be a positive multiple of n_envs ({self.n_envs})")


def evaluate_run(run_dir: str, cfg: ViewShiftConfig, out_dir: Path, taken: set[str] | None = None) -> dict:
    """Success at every angle for one run: ``{"run_dir", "agent", "task", "seed", "label", "success": {angle: rate},
    ...}``. Its episodes go to ``out_dir/<label>``, where ``label`` is ``<agent>_<task>_seed<S>``, suffixed ``_2``,
    ``_3``... when an earlier run of this call (names in ``taken``, updated) had the same one (e.g. an ablation)."""
    from agents.evaluation import Evaluator
    from agents.receding_horizon import RecedingHorizonPolicy
    from agents.restore import restore_policy
    from agents.training import EvalConfig, resolve_device

    device = resolve_device(cfg.device)
    policy, run_cfg, env_factory = restore_policy(run_dir, which=cfg.which, device=device)
    label = base = f"{run_cfg.agent}_{run_cfg.task.replace('/', '_')}_seed{run_cfg.train.seed}"
    taken = set() if taken is None else taken
    n = 2
    while label in taken:
        label, n = f"{base}_{n}", n + 1
    taken.add(label)
    max_steps = cfg.max_steps if cfg.max_steps is not None else run_cfg.eval.max_steps
    record = {"run_dir": str(run_dir), "agent": run_cfg.agent, "task": run_cfg.task, "seed": run_cfg.train.seed,
              "label": label, "success": {}, "success_any": {}, "return_mean": {}}
    for angle in cfg.angles:
        eval_cfg = EvalConfig(episodes=cfg.episodes, n_envs=cfg.n_envs, parallel=cfg.parallel, backend=cfg.backend,
                              max_steps=max_steps, best_k=1, save_video=cfg.save_video, camera_shift_deg=angle,
                              seed=cfg.seed)
        evaluator = Evaluator(env_factory, eval_cfg, out_dir=out_dir / label / f"shift_{angle:g}",
                              policy_factory=RecedingHorizonPolicy.from_policy, device=device)
        try:
            with torch.no_grad():
                result = evaluator(policy)
        finally:
            evaluator.close()
        key = f"{angle:g}"
        record["success"][key] = result["success_rate"]
        record["success_any"][key] = result["success_rate_any"]
        record["return_mean"][key] = result["return_mean"]
        print(f"[rl4d] {label}: shift {angle:g} deg -> success {result['success_rate']:.2f}")
    return record


def merge_results(paths: tuple[str, ...]) -> tuple[list[dict], tuple[float, ...], int, int]:
    """Records of earlier ``viewshift.json`` files -> ``(records, angles, episodes, seed)``; they must agree."""
    records, setting = [], None
    for p in map(Path, paths):
        path = p if p.suffix == ".json" else p / "viewshift.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} does not exist (run viewshift_eval.py with --out_dir {p} first)")
        data = json.loads(path.read_text())
        this = (tuple(float(a) for a in data["angles"]), int(data["episodes"]), int(data["seed"]))
        if setting is not None and this != setting:
            raise ValueError(f"{path} was evaluated with (angles, episodes, seed) = {this}, the others with {setting}: "
                             "only evaluations of the same episodes can share a table")
        setting = this
        for run in data["runs"]:
            if any(r["run_dir"] == run["run_dir"] for r in records):
                raise ValueError(f"{run['run_dir']} appears twice among the merged files (again in {path}); "
                                 "an earlier --merge output would count its runs twice: list each evaluation once")
            records.append(run)
    return records, *setting


def group_runs(records: list[dict], angles) -> list[dict]:
    """Mean and sample std over seeds per (agent, task, variant): runs of one agent and task that differ in another
    setting (an ablation beside its baseline, ``agents.run_variants``) get a row each, ``variant`` naming it."""
    by_agent_task: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in records:
        by_agent_task[(r["agent"], r["task"])].append(r)
    groups: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for (agent, task), runs in by_agent_task.items():
        for r, label in zip(runs, variant_labels([read_run_config(r["run_dir"]) for r in runs])):
            groups[(agent, task, label)].append(r)
    out = []
    for (agent, task, variant), runs in groups.items():
        mean, std = {}, {}
        for a in angles:
            vals = np.array([r["success"][f"{a:g}"] for r in runs], dtype=float)
            mean[f"{a:g}"] = float(vals.mean())
            std[f"{a:g}"] = float(vals.std(ddof=1)) if len(vals) > 1 else 0.0
        avg = float(np.mean(list(mean.values())))
        out.append({"agent": agent, "task": task, "variant": variant, "seeds": len(runs), "mean": mean, "std": std,
                    "average": avg})
    return out


def markdown(records: list[dict], groups: list[dict], angles, episodes: int) -> str:
    cols = [f"{a:g}°" for a in angles]
    lines = [f"View-shift success rate ({episodes} episodes per angle; camera orbited about the vertical axis)", "",
             "| agent | task | seeds | " + " | ".join(cols) + " | average |",
             "|---|---|---|" + "---|" * (len(cols) + 1)]
    for g in groups:
        cells = [f"{g['mean'][f'{a:g}']:.2f} ± {g['std'][f'{a:g}']:.2f}" for a in angles]
        lines.append(f"| {row_name(g)} | {g['task']} | {g['seeds']} | " + " | ".join(cells) + f" | {g['average']:.2f} |")
    lines += ["", "Per run:", "", "| run | agent | seed | " + " | ".join(cols) + " |",
              "|---|---|---|" + "---|" * len(cols)]
    for r in records:
        cells = [f"{r['success'][f'{a:g}']:.2f}" for a in angles]
        lines.append(f"| {r['run_dir']} | {r['agent']} | {r['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(groups: list[dict], angles, path: Path) -> Path:
    """Success vs angle: one panel per task, one line per agent (error bars = std over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.figures import save_figure

    tasks = list(dict.fromkeys(g["task"] for g in groups))
    agents = list(dict.fromkeys(row_name(g) for g in groups))
    fig, axes = plt.subplots(1, len(tasks), figsize=(1.0 + 3.6 * len(tasks), 3.6), dpi=120, squeeze=False,
                             sharey=True)
    for ax, task in zip(axes[0], tasks):
        for g in (g for g in groups if g["task"] == task):
            mean = [g["mean"][f"{a:g}"] for a in angles]
            std = [g["std"][f"{a:g}"] for a in angles]
            ax.errorbar(angles, mean, yerr=std if g["seeds"] > 1 else None, marker="o", capsize=3,
                        color=f"C{agents.index(row_name(g))}",
                        label=f"{row_name(g)} ({g['seeds']} seed{'s' * (g['seeds'] > 1)})")
        ax.set_title(task.split("/")[-1], fontsize=9)
        ax.set_xlabel("camera rotation about the vertical axis (deg)", fontsize=8)
        ax.set_ylim(-0.03, 1.03)
        ax.set_xticks(list(angles))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("success rate")
    return save_figure(fig, path)


def main(argv=None) -> dict:
    from agents.training import parse_config

    cfg = parse_config(ViewShiftConfig, None, argv)
    if not torch.cuda.is_available():
        torch.set_num_threads(1)  # small-op rendering and DDIM loops are faster on one thread (CONVENTIONS.md)
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.merge:
        records, angles, episodes, seed = merge_results(cfg.merge)
    else:
        taken: set[str] = set()
        records = [evaluate_run(r, cfg, out_dir, taken) for r in cfg.run_dirs]
        angles, episodes, seed = cfg.angles, cfg.episodes, cfg.seed
    groups = group_runs(records, angles)
    result = {"angles": list(angles), "episodes": episodes, "seed": seed, "groups": groups, "runs": records}
    (out_dir / "viewshift.json").write_text(json.dumps(result, indent=2) + "\n")
    table = markdown(records, groups, angles, episodes)
    (out_dir / "viewshift.md").write_text(table)
    result["plot"] = str(plot(groups, angles, out_dir / "viewshift.png"))
    print(table)
    print(f"[rl4d] view-shift results in {out_dir}")
    return result


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
