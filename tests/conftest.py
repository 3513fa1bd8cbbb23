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
