"""Train and evaluate the 2D Diffusion Policy baseline (ResNet-18 GroupNorm + Conv1D UNet) on a MetaWorld or
Adroit task, on the same demos, evaluation episodes and seeds as DP3 and DP4.

    python recipes/dp_metaworld.py                                  # quick preset, button-press, CPU
    python recipes/dp_metaworld.py --task adroit/hammer --data.stop_after_success False
    python recipes/dp_metaworld.py --preset paper --train.device cuda

``recipes/dp.py`` with the MetaWorld presets for every task (see ``table_top_quick`` / ``paper`` there);
``recipes/dp.py --task adroit/hammer`` uses the Adroit ones.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `recipes.dp` also when run as a script

from recipes import dp


def main(argv=None) -> dict:
    return dp.main(argv, suite="metaworld")


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
