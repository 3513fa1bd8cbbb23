"""Contact sheet of a multi-view pretraining dataset: a few states x V views, RGB row over depth row per state.

    python scripts/multiview_preview.py --task metaworld/pick-place-v3 --out docs/previews \
        [--states 3] [--num-states 24] [--views 8] [--size 64] [--seed 0] [--cache-dir DIR]

Any task with an expert works (MetaWorld, Adroit relocate / pen, ManiSkill: ``--task maniskill/PickCube-v1``).
Generates (or loads from the cache) the dataset with ``envs.multiview_data.build_multiview_dataset`` and writes
``<out>/multiview_<task with / -> _>.png``. Look at it to check the cameras frame the scene (objects visible, none
behind the camera, none upside-down). Prints the generation speed recorded in the dataset's metadata.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from envs.multiview_data import build_multiview_dataset


def contact_sheet(dataset, num_rows: int, path: str, dpi: int = 60) -> str:
    """Save ``num_rows`` evenly spaced states of ``dataset``: an RGB row (titled with each camera's elevation and
    distance to the target), then a depth row (each view's colours span its nearest 1 % to at most 2.5x that, so the
    far floor does not flatten the scene). Written as a 256-colour PNG to keep it small."""
    from PIL import Image

    td = dataset.tensors
    target = np.asarray(dataset.metadata["generation"]["target"])
    rows = np.linspace(0, len(dataset) - 1, num=min(num_rows, len(dataset))).round().astype(int)
    views = dataset.views_per_state
    fig, axes = plt.subplots(
        2 * len(rows), views, figsize=(1.1 * views, 2.25 * len(rows)), dpi=dpi, squeeze=False
    )
    for r, s in enumerate(rows):
        rgb = td.get("rgb")[s].as_subclass(torch.Tensor).numpy()
        depth = td.get("depth")[s].as_subclass(torch.Tensor).numpy().copy()
        pose = td.get("extrinsics")[s].as_subclass(torch.Tensor).numpy()
        for v in range(views):
            offset = pose[v, :3, 3] - target
            dist = float(np.linalg.norm(offset))
            elev = float(np.degrees(np.arcsin(offset[2] / dist)))
            ax = axes[2 * r, v]
            ax.imshow(rgb[v])
            ax.axis("off")
            ax.set_title(f"el {elev:.0f} d {dist:.2f}", fontsize=6, pad=1)
            d = depth[v]
            valid = d[d > 0]
            lo = float(np.percentile(valid, 1)) if valid.size else 0.0
            d[d == 0] = np.nan
            ax = axes[2 * r + 1, v]
            ax.imshow(d, cmap="viridis", vmin=lo, vmax=max(2.5 * lo, lo + 1e-3))
            ax.axis("off")
        ep, st = int(td.get("episode")[s, 0]), int(td.get("step")[s, 0])
        axes[2 * r, 0].text(
            -0.08,
            0.5,
            f"ep {ep}\nstep {st}",
            transform=axes[2 * r, 0].transAxes,
            fontsize=6,
            ha="right",
            va="center",
        )
    fig.suptitle(f"{dataset.task}: {views} random views per state (rgb / depth)", fontsize=8)
    fig.tight_layout(pad=0.3, h_pad=0.2, w_pad=0.1, rect=(0.03, 0, 1, 0.97))
    fig.canvas.draw()
    image = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])
    plt.close(fig)
    image.quantize(256).save(path, optimize=True)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="metaworld/pick-place-v3")
    parser.add_argument("--out", default="docs/previews")
    parser.add_argument("--states", type=int, default=3, help="rows (states) on the sheet")
    parser.add_argument("--num-states", type=int, default=24, help="states in the generated dataset")
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=2, help="demo episodes to draw the states from")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--dpi", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = build_multiview_dataset(
        args.task,
        num_states=args.num_states,
        views_per_state=args.views,
        image_size=(args.size, args.size),
        seed=args.seed,
        demos_kwargs={"num_episodes": args.episodes},
        cache_dir=args.cache_dir,
    )
    os.makedirs(args.out, exist_ok=True)
    path = contact_sheet(
        dataset,
        args.states,
        os.path.join(args.out, f"multiview_{args.task.replace('/', '_')}.png"),
        dpi=args.dpi,
    )
    gen = dataset.metadata["generation"]
    print(
        f"{dataset}\nwrote {path} ({os.path.getsize(path) / 1024:.0f} KB); generation when built: "
        f"{gen['states_per_s']:.2f} states/s, {gen['views_per_s']:.1f} views/s ({gen['seconds']:.1f} s)"
    )


if __name__ == "__main__":
    main()
