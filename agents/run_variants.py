"""Which settings tell runs apart: so that a results table never averages an ablation into its baseline's row.

A table groups run dirs by agent and task and averages over seeds. Two runs of the same agent and task may still
differ in a setting that changes results (``--model.world_model none`` beside full DP4, a longer budget, other
demos); averaged together they make a row that describes neither. :func:`variant_labels` names, per run, the
settings on which its group's runs disagree (``"model.world_model=none"``), so tables split such groups into one
row per variant, and :func:`check_one_variant` refuses a comparison that would mix them.

Read from each run's ``config.json``. Settings that do not change what a run learns or how it is scored are
ignored (:data:`RUNTIME_ONLY`), and so is the seed; a setting absent from an older run's config (added to the
config since) is not counted as a difference.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["RUNTIME_ONLY", "check_one_variant", "config_differences", "read_run_config", "row_name", "variant_labels"]

#: Dotted config keys (or prefixes ending in ".") that never split a group: where and how a run ran, not what.
RUNTIME_ONLY = (
    "run_dir", "_config_class", "_fingerprint", "wandb.", "train.seed", "train.resume", "train.overwrite",
    "train.progress_bar", "train.num_threads", "train.device", "train.checkpoint_every", "train.keep_checkpoints",
    "train.log_every", "eval.save_video", "eval.video_fps", "eval.n_envs", "eval.parallel", "eval.step_timeout_s",
)


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    """A run dir's ``config.json`` as a dict (empty when the run dir has none)."""
    path = Path(run_dir) / "config.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _flatten(cfg: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in cfg.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = json.dumps(value, sort_keys=True)
    return out


def _runtime_only(key: str) -> bool:
    return any(key == p or (p.endswith(".") and key.startswith(p)) for p in RUNTIME_ONLY)


def config_differences(configs: Sequence[Mapping[str, Any]]) -> dict[str, list[Any]]:
    """``{dotted key: [value per config]}`` for every setting present in all ``configs`` on which they disagree."""
    flat = [_flatten(c) for c in configs]
    if len(flat) < 2:
        return {}
    shared = set(flat[0]).intersection(*flat[1:])
    return {k: [json.loads(f[k]) for f in flat] for k in sorted(shared)
            if not _runtime_only(k) and len({f[k] for f in flat}) > 1}


def variant_labels(configs: Sequence[Mapping[str, Any]]) -> list[str]:
    """Per config, ``"key=value, ..."`` over the settings the configs disagree on (all ``""`` when they agree)."""
    diffs = config_differences(configs)
    return [", ".join(f"{k}={_short(v[i])}" for k, v in diffs.items()) for i in range(len(configs))]


def row_name(group: Mapping[str, Any]) -> str:
    """A table row's agent name: ``"dp4 [model.world_model=none]"`` for a split group, else the agent alone."""
    return f"{group['agent']} [{group['variant']}]" if group.get("variant") else str(group["agent"])


def check_one_variant(configs: Sequence[Mapping[str, Any]], run_dirs: Sequence[str], what: str) -> None:
    """``ValueError`` naming the differing settings when the runs of ``what`` (e.g. ``"dp4 on adroit/door"``) are not
    all the same variant."""
    diffs = config_differences(configs)
    if diffs:
        shown = []
        for key, values in list(diffs.items())[:3]:
            dirs: dict[str, list[str]] = {}
            for value, run_dir in zip(values, run_dirs):
                dirs.setdefault(_short(value), []).append(str(run_dir))
            shown.append(f"{key}: " + ", ".join(f"{v} in {d[0]}" + (f" and {len(d) - 1} more" if len(d) > 1 else "")
                                                for v, d in dirs.items()))
        raise ValueError(f"the runs of {what} differ in {', '.join(diffs)} ({'; '.join(shown)}): they are different "
                         "variants, not seeds of one; compare one variant at a time")


def _short(value: Any) -> str:
    return json.dumps(value) if isinstance(value, (list, dict)) else str(value)
