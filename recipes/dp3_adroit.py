"""Train and evaluate DP3 on an Adroit task (door, hammer, pen, relocate) with demos from rl4d's experts.

    python recipes/dp3_adroit.py                          # quick preset, hammer, CPU
    python recipes/dp3_adroit.py --task door --train.seed 2
    python recipes/dp3_adroit.py --preset paper --train.device cuda

``recipes/dp3.py`` with the Adroit presets (see ``adroit_quick`` / ``adroit_paper`` there).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `recipes.dp3` also when run as a script

from recipes import dp3


def main(argv=None) -> dict:
    return dp3.main(argv, suite="adroit")


if __name__ == "__main__":
    from agents.training.user_errors import run_cli

    run_cli(main)  # user errors: one line on stderr, exit status 2
