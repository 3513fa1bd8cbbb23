"""A labelled figure of what a model renders against what was observed: DP4's world model, DiffuView's views.

One row per sample, titled columns (e.g. ``DynamicGaussianWorldModelLoss.PREVIEW_COLUMNS``: observed vs rendered
RGB-D now, true vs predicted next; DiffuView's pretraining grid: sources, warp-only, generated, true target); tiles are
drawn at >= 128 px (the supervision size upscaled with nearest, so pixels stay visible as pixels); depth uses one
colour scale per row (metres, colour bar at the row's end, black = no depth); every rendered or predicted tile
carries its mean absolute error against the observed one it is paired with (RGB in [0, 1] units; depth in metres
over pixels where both have depth). Columns whose name ends in "depth" are depth maps. Drawn by
``agents.dp4.save_world_model_preview`` and ``recipes/diffuview_pretrain.py``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["save_preview_figure", "tile_errors"]

PAIRS = {"rendered RGB": "observed RGB", "rendered depth": "observed depth",
         "predicted next RGB": "true next RGB", "predicted next depth": "true next depth"}
"""each rendered / predicted column and the observation it is scored against."""


def tile_errors(frames: Mapping[str, np.ndarray], pairs: Mapping[str, str] = PAIRS) -> dict[str, float]:
    """Mean absolute error of every paired tile (``pairs``: column -> reference column); NaN for depth without
    overlap."""
    errors = {}
    for pred, true in pairs.items():
        p, t = np.asarray(frames[pred], dtype=np.float64), np.asarray(frames[true], dtype=np.float64)
        if pred.endswith("depth"):
            both = (p > 0) & (t > 0)
            errors[pred] = float(np.abs(p - t)[both].mean()) if both.any() else float("nan")
        else:
            errors[pred] = float(np.abs(p - t).mean())
    return errors


def save_preview_figure(samples: Sequence[Mapping[str, np.ndarray]], columns: Sequence[str], path: str | Path,
                        title: str = "", tile_px: int = 128, pairs: Mapping[str, str] = PAIRS) -> Path:
    """Draw ``samples`` (per row ``{column: [h, w, 3] RGB in [0, 1] or [h, w] depth}``) as a labelled PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.figures import save_figure

    rows, cols, dpi = len(samples), len(columns), 100
    inch = max(tile_px, 128) / dpi
    fig, axes = plt.subplots(rows, cols + 1, figsize=(inch * cols + 0.6, inch * rows + 0.7), dpi=dpi, squeeze=False,
                             gridspec_kw={"width_ratios": [1] * cols + [0.08]})
    for r, frames in enumerate(samples):
        depths = [np.asarray(frames[c]) for c in columns if c.endswith("depth")]
        valid = np.concatenate([d[d > 0] for d in depths]) if depths else np.zeros(0)
        lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 1.0)
        errors = tile_errors(frames, pairs)
        image = None
        for c, name in enumerate(columns):
            ax = axes[r, c]
            tile = np.asarray(frames[name])
            if name.endswith("depth"):
                cmap = matplotlib.colormaps["viridis_r"].with_extremes(bad="black")
                image = ax.imshow(np.ma.masked_where(tile <= 0, tile), cmap=cmap, vmin=lo, vmax=hi,
                                  interpolation="nearest")
            else:
                ax.imshow(np.clip(tile, 0, 1), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=8)
            if name in errors:
                unit = " m" if name.endswith("depth") else ""
                ax.set_xlabel(f"L1 {errors[name]:.3f}{unit}", fontsize=7)
        if image is not None:
            bar = fig.colorbar(image, cax=axes[r, cols])
            bar.set_label("depth (m)", fontsize=7)
            bar.ax.tick_params(labelsize=6)
        else:
            axes[r, cols].axis("off")
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)
