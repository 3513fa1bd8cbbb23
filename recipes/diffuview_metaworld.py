"""Train and evaluate the DiffuView policy on a MetaWorld task from one fixed camera.

    python recipes/diffuview_pretrain.py --run_dir runs/diffuview_pretrain/seed0         # stage 1 (once)
    python recipes/diffuview_metaworld.py --model.pretrained runs/diffuview_pretrain/seed0  # stage 2
    python recipes/diffuview_metaworld.py                      # no --model.pretrained: backbone from scratch
    python recipes/diffuview_metaworld.py --model.use_film False --model.moe_top_k 1   # ablations
    python recipes/diffuview_metaworld.py --preset paper --train.device cuda

``recipes/diffuview.py`` with the MetaWorld presets (observations, pretrained backbone and instruction: see there).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `recipes.diffuview` also when run as a script

from recipes import diffuview


def main(argv=None) -> dict:
    return diffuview.main(argv, suite="metaworld")


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
