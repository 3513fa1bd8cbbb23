"""Train and evaluate DP3 (point cloud + state -> Conv1D diffusion UNet) on a MetaWorld task.

    python recipes/dp3_metaworld.py                                   # quick preset, button-press, CPU minutes
    python recipes/dp3_metaworld.py --task drawer-open-v3 --train.seed 1
    python recipes/dp3_metaworld.py --preset paper --train.device cuda --wandb.mode online
    python recipes/dp3_metaworld.py --resume                          # continue a killed run

``recipes/dp3.py`` with the MetaWorld presets (see ``table_top_quick`` / ``table_top_paper`` there).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `recipes.dp3` also when run as a script

from recipes import dp3


def main(argv=None) -> dict:
    return dp3.main(argv, suite="metaworld")


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
