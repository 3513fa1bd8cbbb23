"""``--data.source`` values: ``expert`` (collect with the task's expert) or ``kind:PATH`` (import a demo file).

Kept apart from the importers (``envs.imported_demos``, which need torch) so that ``DataConfig`` checks a source
when a recipe's arguments are parsed without importing torch (a recipe's ``--help`` stays fast).
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["IMPORTERS", "parse_source"]

IMPORTERS: dict[str, str] = {"zarr": "envs.zarr_demos:import_zarr", "lerobot": "envs.lerobot_demos:import_lerobot"}
"""``--data.source`` kinds -> ``module:function`` with the signature of :func:`envs.zarr_demos.import_zarr`."""


def parse_source(source: str) -> tuple[str, Path] | None:
    """``"zarr:PATH"`` / ``"lerobot:PATH"`` -> ``(kind, PATH)``; None for ``"expert"``; ValueError otherwise."""
    if source == "expert":
        return None
    kind, sep, path = source.partition(":")
    if not sep or kind not in IMPORTERS or not path:
        raise ValueError(f"data.source must be 'expert' or one of {[k + ':PATH' for k in IMPORTERS]}, got {source!r}")
    return kind, Path(path).expanduser()
