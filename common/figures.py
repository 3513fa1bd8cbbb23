"""``save_figure``: the one way rl4d writes a matplotlib figure (layout, folder, PNG, memory released).

Every picture (run curves, world-model previews, results and view-shift plots) ends the same way; doing it in one
place keeps them alike (tight layout, parent folders made, the figure closed so long runs do not accumulate them).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["save_figure"]


def save_figure(fig: Any, path: str | Path, rect: tuple[float, float, float, float] | None = None) -> Path:
    """Tight-layout ``fig`` (inside ``rect``, figure fractions (left, bottom, right, top), when given: room left
    for a figure legend), write it to ``path`` (parents created) and close it; returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fig.tight_layout(rect=rect)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
