"""Save one PNG per task with RGB, colour-mapped depth and a 3D scatter of the point cloud (to eyeball envs).

    python scripts/render_previews.py --out docs/previews [--tasks adroit/door metaworld/reach-v3] [--size 128]
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from envs import list_tasks, make_env  # noqa: E402

DEFAULT_TASKS = list_tasks("adroit") + [
    "metaworld/button-press-v3",
    "metaworld/reach-v3",
    "metaworld/drawer-open-v3",
    "metaworld/door-open-v3",
    "metaworld/pick-place-v3",
]


def preview(task: str, out_dir: str, size: int, steps: int) -> str:
    env = make_env(task, image_size=(size, size), num_points=1024, seed=0)
    td = env.reset()
    for _ in range(steps):  # a few random actions so the scene is not exactly at its reset pose
        td = env.rand_step(td)["next"]
    env.close()
    rgb, depth, pc = td["pixels"].numpy(), td["depth"].numpy(), td["point_cloud"].numpy()
    fig = plt.figure(figsize=(9, 3), dpi=80)
    ax = fig.add_subplot(1, 3, 1)
    ax.imshow(rgb)
    ax.set_title("rgb", fontsize=9)
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 2)
    masked = depth.copy()
    masked[masked == 0] = float("nan")
    im = ax.imshow(masked, cmap="viridis")
    fig.colorbar(im, ax=ax, fraction=0.046, label="m")
    ax.set_title("depth (white = invalid)", fontsize=9)
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    ax.scatter(pc[:, 0], pc[:, 1], pc[:, 2], c=pc[:, 3:6].clip(0, 1), s=2)
    ax.set_title(f"point cloud ({len(pc)} pts, world)", fontsize=9)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.view_init(elev=35, azim=-70)
    fig.suptitle(task, fontsize=10)
    fig.tight_layout()
    path = os.path.join(out_dir, task.replace("/", "_") + ".png")
    fig.savefig(path)
    plt.close(fig)
    return path


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="docs/previews")
    parser.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    for task in args.tasks:
        print(preview(task, args.out, args.size, args.steps))


if __name__ == "__main__":
    main()
