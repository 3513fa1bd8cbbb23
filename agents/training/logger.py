"""Metrics logging: always a local ``metrics.jsonl`` in the run dir, plus wandb (offline by default).

``WANDB_DIR`` is set to the run dir so wandb's files stay with the run; offline mode never opens a network
connection (sync later with ``wandb sync <run_dir>/wandb/offline-run-*``). The wandb run id is kept in
``<run_dir>/wandb_id.txt`` so a resumed run appends to the same wandb run.

A resumed run computes again the steps between its checkpoint and the point where the earlier process stopped.
Their JSONL records are replaced (:meth:`RunLogger.drop_records_after`), but wandb cannot take a logged value
back, so the logger sends wandb only what the earlier processes had not sent: per key, the steps after the last
one the JSONL recorded for it (an evaluation the earlier process never finished is still sent).

Our own, not TorchRL's loggers: they write no JSONL (``CSVLogger`` writes a CSV file per scalar), and
``WandbLogger`` would wrap the same ``wandb.init``/``log`` calls, its ``log_video`` wanting moviepy and frame
tensors, not the MP4 the evaluator wrote.
"""
from __future__ import annotations

import json
import math
import os
import secrets
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from agents.training.config import WandbConfig

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = ["RunLogger", "drop_records_after", "read_records"]


def _to_python(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        return value.item() if value.numel() == 1 else value.tolist()
    if hasattr(value, "item") and getattr(value, "size", 2) == 1:  # numpy scalars
        return value.item()
    return value


class RunLogger:
    """``log(metrics, step)`` to JSONL (+ wandb); ``log_video(path, step)``; ``close()``.

    Args:
        run_dir: the run directory (``metrics.jsonl`` and ``wandb/`` go there).
        cfg: wandb settings; ``mode="disabled"`` logs to JSONL only.
        config: the resolved run config as a dict (sent to wandb's run config).
    """

    def __init__(self, run_dir: str | Path, cfg: WandbConfig | None = None, config: Mapping[str, Any] | None = None,
                 jsonl_name: str = "metrics.jsonl") -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.cfg = cfg or WandbConfig(mode="disabled")
        self.path = self.run_dir / jsonl_name
        self._file = open(self.path, "a", buffering=1)  # noqa: SIM115 - kept open for the logger's life
        self._wandb_run = None
        self._wandb_sent: dict[str, int] = {}  # key -> last step an earlier process of this run sent to wandb
        if self.cfg.mode != "disabled":
            self._wandb_run = self._init_wandb(config)

    def _init_wandb(self, config: Mapping[str, Any] | None):
        os.environ["WANDB_DIR"] = str(self.run_dir.resolve())
        if self.cfg.mode == "offline":
            os.environ["WANDB_MODE"] = "offline"
        os.environ.setdefault("WANDB_SILENT", "true")
        import wandb

        id_file = self.run_dir / "wandb_id.txt"
        run_id = id_file.read_text().strip() if id_file.exists() else secrets.token_hex(4)
        id_file.write_text(run_id + "\n")
        return wandb.init(
            project=self.cfg.project, entity=self.cfg.entity, group=self.cfg.group, tags=list(self.cfg.tags),
            name=self.cfg.name or self.run_dir.name, mode=self.cfg.mode, dir=str(self.run_dir), id=run_id,
            resume="allow", config=dict(config or {}),
        )

    def log(self, metrics: Mapping[str, Any], step: int) -> None:
        clean = {k: _to_python(v) for k, v in metrics.items()}
        record = {"step": int(step), "time": round(time.time(), 3), **clean}
        self._file.write(json.dumps(record, default=_json_default) + "\n")
        if self._wandb_run is not None:
            new = {k: v for k, v in clean.items() if isinstance(v, (int, float)) and self._unsent(k, step)}
            if new:
                self._wandb_run.log(new, step=int(step))

    def _unsent(self, key: str, step: int) -> bool:
        """False for a replayed step: an earlier process of this run already sent ``key`` at ``step`` or later."""
        return int(step) > self._wandb_sent.get(key, -1)

    def drop_records_after(self, step: int) -> int:
        """Remove the JSONL records past ``step`` (a resumed run writes them again); returns how many. What the
        records held was sent to wandb already: those keys and steps are not sent again."""
        self._file.close()
        try:
            for record in read_records(self.path):
                for key in record.keys() - {"step", "time"}:
                    self._wandb_sent[key] = max(self._wandb_sent.get(key, -1), record["step"])
            return drop_records_after(self.path, step)
        finally:
            self._file = open(self.path, "a", buffering=1)  # noqa: SIM115 - kept open for the logger's life

    def log_video(self, path: str | Path, step: int, key: str = "eval/video", fps: int = 20) -> None:
        """Record a saved GIF/MP4 (path in the JSONL; the file itself in wandb)."""
        self._file.write(json.dumps({"step": int(step), "time": round(time.time(), 3), key: str(path)}) + "\n")
        if self._wandb_run is not None and self._unsent(key, step):
            import wandb

            self._wandb_run.log({key: wandb.Video(str(path), fps=fps)}, step=int(step))

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()
        if self._wandb_run is not None:
            self._wandb_run.finish()
            self._wandb_run = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of the JSONL file ``path`` that have an integer ``step`` (a torn last line is skipped)."""
    path = Path(path)
    records = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            records.append(record)
    return records


def drop_records_after(path: str | Path, step: int) -> int:
    """Rewrite the JSONL file ``path`` without the records whose ``step`` exceeds ``step`` (and without lines that
    do not parse: the torn last line of a killed run); returns how many lines went. Atomic (temp + rename)."""
    path = Path(path)
    if not path.is_file():
        return 0
    lines = path.read_text().splitlines()
    kept = []
    for line in lines:
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int) and record["step"] > step:
            continue
        kept.append(line)
    if len(kept) != len(lines):
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text("".join(f"{line}\n" for line in kept))
        os.replace(tmp, path)
    return len(lines) - len(kept)


def _json_default(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return str(value)
