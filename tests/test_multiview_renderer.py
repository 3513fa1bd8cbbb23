"""The one multi-view render loop (``envs/multiview_renderer.py``) with a fake simulator hook: no renderer, fast.

The real hooks (MuJoCo, ManiSkill) are tested against ``make_env`` in tests/test_multiview_data.py and
tests/test_multiview_maniskill.py."""

from __future__ import annotations

import types

import numpy as np
import pytest

import envs.factory
from envs.multiview_renderer import MultiViewRendererBase


class _PoseStamp(MultiViewRendererBase):
    """Each picture is filled with its pose's x (rgb) and y (depth): which view landed where is visible."""

    intrinsics = np.eye(3, dtype=np.float32)

    def __init__(self, env, image_size):
        super().__init__(env, image_size)
        self.seen: list[np.ndarray] = []

    def default_pose(self) -> np.ndarray:
        return np.eye(4, dtype=np.float32)

    def render_view(self, pose):
        self.seen.append(pose)
        h, w = self.image_size
        return np.full((h, w, 3), int(pose[0, 3]), np.uint8), np.full((h, w), pose[1, 3], np.float32)


@pytest.fixture
def fake_env(monkeypatch):
    monkeypatch.setattr(envs.factory, "get_sim", lambda env: "sim")
    return types.SimpleNamespace(task="task")


def _poses(xs) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(xs), 1, 1))
    poses[:, 0, 3] = xs
    poses[:, 1, 3] = np.asarray(xs) / 10.0
    return poses  # float64, as callers may pass them


def test_render_stacks_one_picture_per_pose_in_order(fake_env):
    renderer = _PoseStamp(fake_env, (5, 7))
    assert renderer.sim == "sim" and renderer.task == "task" and renderer.image_size == (5, 7)
    rgb, depth = renderer.render(_poses([3, 1, 2]))
    assert rgb.shape == (3, 5, 7, 3) and rgb.dtype == np.uint8
    assert depth.shape == (3, 5, 7) and depth.dtype == np.float32
    assert rgb[:, 0, 0, 0].tolist() == [3, 1, 2]
    np.testing.assert_allclose(depth[:, 4, 6], [0.3, 0.1, 0.2], rtol=1e-6)
    assert all(p.dtype == np.float32 and p.shape == (4, 4) for p in renderer.seen)  # the hook gets float32 [4, 4]
    rgb, depth = renderer.render(_poses([9])[0])  # one pose [4, 4] is one view
    assert rgb.shape == (1, 5, 7, 3) and rgb[0, 0, 0, 0] == 9 and depth.shape == (1, 5, 7)
    renderer.close()  # nothing owned: a no-op


@pytest.mark.parametrize("size", [(0, 8), (8,), (8, 8, 3)])
def test_bad_image_size_is_refused(fake_env, size):
    with pytest.raises(ValueError, match="image_size"):
        _PoseStamp(fake_env, size)


def test_the_hooks_are_required(fake_env):
    with pytest.raises(TypeError, match="abstract"):
        MultiViewRendererBase(fake_env, (8, 8))
