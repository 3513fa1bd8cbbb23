"""Which demonstrations a run trained on, recorded in its run dir, so that a resume or a restore uses exactly those.

The demo cache is keyed by the data settings *and* the expert's version (``envs.demos``): after an expert fix bumps
its version, the same config names a different cache folder, whose episodes may differ (the Adroit fix of
2b5243d changed each collection's first episode). Without a record a resumed run would go on training on other
demos, and a restored one (``agents.restore``: held-out losses, gradient shares) would measure the wrong ones,
both silently. ``<run_dir>/demos.json`` holds the folder, its config and the checksum of every column;
:func:`run_demos` serves that folder while it exists and verifies, else collects by the config and refuses
(one :class:`DemosChanged` line) if what it gets differs from the record.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.run_failure import RunFailure

__all__ = ["DEMO_RECORD", "DemosChanged", "demo_record", "run_demos", "write_demo_record"]

DEMO_RECORD = "demos.json"


class DemosChanged(RunFailure):
    """The demos a run dir recorded are gone and the ones its config gives now differ from them."""


def demo_record(demos: Any) -> dict:
    """``{"path", "config", "num_rows", "column_checksums"}`` of a ``DemoDataset``."""
    meta = demos.metadata
    return {"path": str(Path(demos.path).resolve()), "config": meta.get("config"), "num_rows": len(demos),
            "column_checksums": meta.get("column_checksums", {})}


def write_demo_record(run_dir: str | os.PathLike, demos: Any) -> None:
    """Write ``<run_dir>/demos.json`` (atomically: a killed write leaves the old record or none)."""
    path = Path(run_dir) / DEMO_RECORD
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(demo_record(demos), indent=1, default=str) + "\n")
    os.replace(tmp, path)


def _read_record(run_dir: Path) -> dict | None:
    path = run_dir / DEMO_RECORD
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:  # a torn or hand-edited record: say so, do not guess
        raise DemosChanged(f"{path} is not valid JSON: cannot tell which demos this run trained on") from None


def _differences(record: dict, demos: Any) -> list[str]:
    """What differs between the record and ``demos``: row count, and the checksum of each column both have."""
    now = demo_record(demos)
    out = [] if record.get("num_rows") == now["num_rows"] else [f"rows {record.get('num_rows')} -> {now['num_rows']}"]
    old, new = record.get("column_checksums") or {}, now["column_checksums"]
    out += [f"column {k!r}" for k in sorted(set(old) & set(new)) if old[k] != new[k]]
    if not (set(old) & set(new)) and record.get("config") != now["config"]:
        out.append("config")  # no checksums to compare (legacy folders): the settings must match
    return out


def run_demos(run_dir: str | os.PathLike, cfg: Any, data_keys: Sequence[str], rebuild: bool = False,
              use_record: bool = True) -> Any:
    """The run's demonstrations: the folder its record names (while it exists and verifies), else those of its
    config (``agents.imitation.training_demos``), checked against the record; no record (or
    ``use_record=False``, a new run): the config's. Raises :class:`DemosChanged` when the record's folder is gone
    and the config now gives other demos."""
    from agents.imitation import training_demos
    from envs.demos import DemoDataset

    run_dir = Path(run_dir)
    record = _read_record(run_dir) if use_record else None
    if record is None:
        return training_demos(cfg, data_keys, rebuild=rebuild)
    recorded = Path(record["path"])
    if recorded.is_dir():
        try:
            demos = DemoDataset.load(recorded)
        except (FileNotFoundError, ValueError):
            demos = None
        if demos is not None and set(data_keys) <= set(demos.data.keys()) and not _differences(record, demos):
            return demos
    demos = training_demos(cfg, data_keys)
    changed = _differences(record, demos)
    if changed:
        raise DemosChanged(
            f"{run_dir} trained on the demos in {recorded} (expert version "
            f"{(record.get('config') or {}).get('expert_version')}), which are gone or no longer verify, and its "
            f"config now gives other demos ({', '.join(changed)}; {demos.path}): restore that folder to continue "
            "this run, or start a new run")
    return demos
