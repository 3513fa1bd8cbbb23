"""A recipe's ``--help`` lists ``--preset``, ``--resume`` and ``--overwrite`` and answers without importing torch,
TorchRL or a simulator (those load once a run starts): ~48 s -> ~5 s on the loaded 2-core box."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "diffusers", "torchrl", "tensordict", "mujoco", "metaworld")
HELP = """
import runpy, sys
sys.argv = [{path!r}, "--help"]
try:
    runpy.run_path({path!r}, run_name="__main__")
except SystemExit as exit_:
    status = exit_.code
print("exit", status, "heavy", [m for m in {heavy!r} if m in sys.modules], file=sys.stderr)
"""


@pytest.mark.parametrize("recipe", ["dp", "dp3", "dp4", "dp_metaworld", "dp3_metaworld", "dp3_adroit", "dp4_metaworld",
                                    "dp4_adroit"])
def test_help_lists_the_run_flags_and_imports_no_torch_or_simulator(recipe):
    path = f"recipes/{recipe}.py"
    out = subprocess.run([sys.executable, "-c", HELP.format(path=path, heavy=HEAVY)], capture_output=True, text=True,
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}, timeout=300,
                         check=False)
    assert "exit 0 heavy []" in out.stderr, out.stderr[-2000:]
    assert "--preset NAME" in out.stdout and "--train.resume" in out.stdout and "--resume" in out.stdout
    assert "--overwrite" in out.stdout and "--data.num_demos" in out.stdout
