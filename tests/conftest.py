"""Test-wide settings: headless MuJoCo, one torch thread (small ops are 3-13x slower with two on 2 cores), offline
hubs, and the ``rl4d_cache`` fixture."""

import os
from pathlib import Path

os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import pytest
import torch

# envs sets MUJOCO_GL=egl (headless MuJoCo) on import: before any test imports mujoco.
import envs  # noqa: F401

torch.set_num_threads(1)


@pytest.fixture
def rl4d_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``RL4D_CACHE`` pointed at ``tmp_path / "cache"`` (not created) for one test: demos and datasets the test
    builds stay out of the user's cache."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("RL4D_CACHE", str(cache))
    return cache


@pytest.fixture(scope="session")
def tiny_dp3_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One tiny DP3 MetaWorld run (reach-v3, 2 demos, 4 steps, checkpoints at 2 and 4, one evaluation episode),
    trained once per session with its own cache: ``(run_dir, summary)``. Shared by the tests that need a finished
    run; a test that changes files copies the run first."""
    from _tiny_runs import tiny_recipe_args

    from recipes import dp3_metaworld

    root = tmp_path_factory.mktemp("tiny_dp3")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RL4D_CACHE", str(root / "cache"))
        summary = dp3_metaworld.main(tiny_recipe_args(root / "run"))
    return root / "run", summary
