"""Train and evaluate DP4 (DP3 + global voxel encoder + dynamic Gaussian world model loss) on an Adroit task.

    python recipes/dp4_adroit.py                                     # quick preset, hammer, <= 30 min on 2 cores
    python recipes/dp4_adroit.py --task door --model.world_model rgbd   # an ablation (none|rgb|rgbd|rgbd_dynamics)
    python recipes/dp4_adroit.py --preset paper --train.device cuda --wandb.mode online
    python recipes/dp4_adroit.py --resume                            # continue a killed run

``recipes/dp4.py`` with the Adroit presets; it writes the same world-model previews and curves.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `recipes.dp4` also when run as a script

from recipes import dp4


def main(argv=None) -> dict:
    return dp4.main(argv, suite="adroit")


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
