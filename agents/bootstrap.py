"""How sure is "agent A beats agent B"? A bootstrap interval of the success difference over seeds x episodes.

A results table gives each agent's mean +- std over a few training seeds, which says little about whether a 10-point
gap is real when each seed is scored on 20 episodes. This module resamples both sources of noise: the training seeds
(each agent's runs, drawn with replacement, independently per agent) and the evaluation episodes (drawn with
replacement, the *same* draw for both agents, because every agent is scored on the same episode seeds and so on the
same initial states). The interval is the percentile interval of ``mean(A) - mean(B)`` over the draws.

Per-episode outcomes come from each run's final evaluation record ``eval/eval_step_<step>.json`` (written by
:class:`agents.evaluation.Evaluator`), so nothing is re-run, or from a re-evaluation of the runs' checkpoints by
``recipes/viewshift_eval.py`` (``viewshift_episodes``: e.g. runs that were evaluated on validation episodes during
training, scored afterwards on the reported ones).
"""
from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents.evaluation import _dotted, _read_evals
from agents.run_variants import check_one_variant, read_run_config


@dataclass(frozen=True)
class RunEpisodes:
    """One run's final evaluation: ``outcomes[episode_seed] = 1.0 / 0.0`` (or the value of another per-episode key)."""

    run_dir: str
    agent: str
    task: str
    seed: int | None
    step: int
    outcomes: Mapping[int, float]


def final_episodes(run_dir: str | Path, key: str = "success") -> RunEpisodes:
    """Per-episode ``key`` (``success``: last step; ``success_any``: any step) of a run's final evaluation."""
    rd = Path(run_dir)
    cfg_path = rd / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{rd} has no config.json (not a run dir?)")
    cfg = json.loads(cfg_path.read_text())
    step = int(_read_evals(rd)[-1]["step"])
    path = rd / "eval" / f"eval_step_{step:08d}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: the final evaluation's per-episode record is needed")
    return RunEpisodes(run_dir=str(rd), agent=str(cfg.get("agent")), task=str(cfg.get("task")),
                       seed=_dotted(cfg, "train.seed"), step=step, outcomes=_episode_outcomes(path, key))


def _episode_outcomes(path: Path, key: str) -> dict[int, float]:
    """``{episode seed: per-episode key}`` of an Evaluator record (``eval_*.json`` with ``per_episode`` rows)."""
    episodes = json.loads(path.read_text()).get("per_episode") or []
    if not episodes or key not in episodes[0]:
        raise KeyError(f"{path} has no per-episode {key!r}; keys: {sorted(episodes[0]) if episodes else []}")
    return {int(e["seed"]): float(e[key]) for e in episodes}


def viewshift_episodes(out_dir: str | Path, angle: float = 0.0, key: str = "success") -> list[RunEpisodes]:
    """Per-episode ``key`` of every run in a ``recipes/viewshift_eval.py`` output dir at camera shift ``angle``
    (``step`` is -1: the re-evaluated checkpoint is each run's newest)."""
    out = Path(out_dir)
    summary = out / "viewshift.json"
    if not summary.exists():
        raise FileNotFoundError(f"{summary} does not exist (not a viewshift_eval.py output dir?)")
    runs = []
    for run in json.loads(summary.read_text())["runs"]:
        files = sorted((out / run["label"] / f"shift_{angle:g}").glob("eval_*.json"))
        if not files:
            raise FileNotFoundError(f"{out / run['label']} has no evaluation at shift {angle:g} deg")
        runs.append(RunEpisodes(run_dir=run["run_dir"], agent=run["agent"], task=run["task"], seed=run["seed"],
                                step=-1, outcomes=_episode_outcomes(files[-1], key)))
    return runs


def _outcome_matrix(runs: Sequence[RunEpisodes], episode_seeds: Sequence[int]) -> np.ndarray:
    """``[runs, episodes]`` outcomes aligned on ``episode_seeds``."""
    return np.array([[r.outcomes[s] for s in episode_seeds] for r in runs], dtype=float)


def common_episode_seeds(runs: Iterable[RunEpisodes]) -> list[int]:
    """The episode seeds every run was scored on; a run scored on other episodes is an error, not a silent drop."""
    runs = list(runs)
    seeds = set(runs[0].outcomes)
    for r in runs[1:]:
        if set(r.outcomes) != seeds:
            raise ValueError(f"{r.run_dir} was evaluated on other episodes than {runs[0].run_dir} "
                             f"({len(set(r.outcomes) ^ seeds)} seeds differ): compare runs with the same eval.seed "
                             f"and eval.episodes")
    return sorted(seeds)


def bootstrap_difference(a: np.ndarray, b: np.ndarray, n_boot: int = 10_000, ci: float = 0.95,
                         seed: int = 0) -> dict[str, float]:
    """Bootstrap ``mean(a) - mean(b)`` for outcome matrices ``a`` ``[runs_a, E]`` and ``b`` ``[runs_b, E]``.

    Column ``e`` of both is the same evaluation episode. Each draw resamples the rows of ``a`` and of ``b``
    independently and one set of ``E`` columns shared by both. Returns the observed difference, the interval,
    the bootstrap std and ``p_not_greater`` (the fraction of draws with a difference <= 0).
    """
    return bootstrap_task_average([(a, b)], n_boot=n_boot, ci=ci, seed=seed)


def bootstrap_task_average(pairs: Sequence[tuple[np.ndarray, np.ndarray]], n_boot: int = 10_000, ci: float = 0.95,
                           seed: int = 0) -> dict[str, float]:
    """Bootstrap of the task-averaged difference ``mean_t(mean(a_t) - mean(b_t))``, every task resampled per draw.

    ``pairs`` holds one ``(a_t, b_t)`` of outcome matrices per task (see :func:`bootstrap_difference`).
    """
    if not 0 < ci < 1:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    rng = np.random.default_rng(seed)
    diffs = np.zeros(n_boot)
    for a, b in pairs:
        if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
            raise ValueError(f"outcome matrices must be [runs, episodes] over the same episodes, "
                             f"got {a.shape}, {b.shape}")
        cols = rng.integers(a.shape[1], size=(n_boot, a.shape[1]))
        diffs += _resampled_means(a, cols, rng) - _resampled_means(b, cols, rng)
    diffs /= len(pairs)
    observed = float(np.mean([a.mean() - b.mean() for a, b in pairs]))
    lo, hi = np.quantile(diffs, [(1 - ci) / 2, (1 + ci) / 2])
    return {"difference": observed, "ci_low": float(lo), "ci_high": float(hi), "boot_std": float(diffs.std(ddof=1)),
            "p_not_greater": float((diffs <= 0).mean()), "ci": ci, "n_boot": n_boot}


def _resampled_means(m: np.ndarray, cols: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Mean of ``m`` over rows drawn with replacement and the given column draws: ``[n_boot]``."""
    n_boot = cols.shape[0]
    rows = rng.integers(m.shape[0], size=(n_boot, m.shape[0]))
    picked = m[rows[:, :, None], cols[:, None, :]]  # [n_boot, runs, episodes]
    return picked.mean(axis=(1, 2))


def compare_agents(runs: Sequence[RunEpisodes], agent_a: str, agent_b: str, n_boot: int = 10_000,
                   ci: float = 0.95, seed: int = 0) -> list[dict]:
    """Per task (and pooled over tasks, as the mean of task means) the bootstrap of ``agent_a - agent_b``.

    The pooled row resamples every task in the same draw, so its interval is that of the difference of the
    task-averaged success rates (the number papers report as "average over tasks").
    """
    tasks = sorted({r.task for r in runs if r.agent in (agent_a, agent_b)})
    rows, per_task = [], []
    for task in tasks:
        ra = [r for r in runs if r.task == task and r.agent == agent_a]
        rb = [r for r in runs if r.task == task and r.agent == agent_b]
        if not ra or not rb:
            missing = agent_a if not ra else agent_b
            raise ValueError(f"no {missing} run on {task}: both agents need runs on every task compared")
        for agent, group in ((agent_a, ra), (agent_b, rb)):  # an ablation is not a seed of its baseline
            check_one_variant([read_run_config(r.run_dir) for r in group], [r.run_dir for r in group],
                              f"{agent} on {task}")
        eps = common_episode_seeds([*ra, *rb])
        a, b = _outcome_matrix(ra, eps), _outcome_matrix(rb, eps)
        per_task.append((a, b))
        rows.append({"task": task, "runs_a": len(ra), "runs_b": len(rb), "episodes": len(eps),
                     "mean_a": float(a.mean()), "mean_b": float(b.mean()),
                     **bootstrap_difference(a, b, n_boot=n_boot, ci=ci, seed=seed)})
    if len(per_task) > 1:
        rows.append({"task": "mean over tasks", "runs_a": sum(r["runs_a"] for r in rows),
                     "runs_b": sum(r["runs_b"] for r in rows), "episodes": sum(r["episodes"] for r in rows),
                     "mean_a": float(np.mean([r["mean_a"] for r in rows])),
                     "mean_b": float(np.mean([r["mean_b"] for r in rows])),
                     **bootstrap_task_average(per_task, n_boot=n_boot, ci=ci, seed=seed)})
    return rows


def comparison_table(rows: Sequence[Mapping], agent_a: str, agent_b: str) -> str:
    """Markdown table of :func:`compare_agents` rows (rates in percent)."""
    pct = round(100 * rows[0]["ci"]) if rows else 95
    header = ["task", f"{agent_a} runs", f"{agent_b} runs", "episodes", f"{agent_a} (%)", f"{agent_b} (%)",
              f"{agent_a} - {agent_b} (points)", f"{pct} % bootstrap interval", "P(diff <= 0)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lines.append("| " + " | ".join([
            r["task"], str(r["runs_a"]), str(r["runs_b"]), str(r["episodes"]), f"{100 * r['mean_a']:.1f}",
            f"{100 * r['mean_b']:.1f}", f"{100 * r['difference']:+.1f}",
            f"[{100 * r['ci_low']:+.1f}, {100 * r['ci_high']:+.1f}]", f"{r['p_not_greater']:.3f}",
        ]) + " |")
    return "\n".join(lines)
