"""Rollout videos: the tile layout and outcome marks, the MP4/GIF writer, and frames recorded on a real MetaWorld
env at a viewing size (the policy's own camera, its observations untouched)."""
from __future__ import annotations

import functools

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from agents import rollout_video
from agents.evaluation import Evaluator, _consecutive_seeds_env
from agents.rollout_video import FAILURE_RGB, SUCCESS_RGB, tile_episodes, write_video
from agents.training import EvalConfig
from agents.video_frames import VideoFrames
from envs import make_env

torch.set_num_threads(1)
TASK = "metaworld/reach-v3"


def _solid(length: int, value: int, size: int = 64) -> np.ndarray:
    return np.full((length, size, size, 3), value, dtype=np.uint8)


def test_episodes_are_tiled_row_major_with_outcome_borders_labels_and_held_last_frames():
    episodes = [_solid(5, 10), _solid(3, 100), _solid(4, 200)]
    clip = tile_episodes(episodes, [True, False, True], border=3)
    assert clip.shape == (5, 128, 128, 3)  # 3 episodes -> 2 x 2 grid, as long as the longest
    centre = (40, 32)  # below the label strip
    assert clip[0, centre[0], centre[1]].tolist() == [10] * 3  # ep 0 top left
    assert clip[0, centre[0], 64 + centre[1]].tolist() == [100] * 3  # ep 1 top right
    assert clip[0, 64 + centre[0], centre[1]].tolist() == [200] * 3  # ep 2 bottom left
    assert not clip[:, 64:, 64:].any()  # the empty cell stays black
    assert clip[0, 63, 10].tolist() == list(SUCCESS_RGB) and clip[0, 63, 74].tolist() == list(FAILURE_RGB)
    assert clip[4, 40, 96].tolist() == [100] * 3  # ep 1 (3 frames) holds its last frame
    strip = clip[0, 3:14, 3:60].astype(int)  # the label: text in the outcome colour (antialiased) on black
    assert (strip == 0).all(-1).any() and ((strip[..., 1] > 90) & (strip[..., 0] < 60)).any()
    assert not np.array_equal(clip[1, :16, :64], clip[2, :16, :64])  # the step counter changes


def test_tiling_refuses_mismatched_inputs():
    with pytest.raises(ValueError, match="one success flag per episode"):
        tile_episodes([_solid(2, 0)], [True, False])
    with pytest.raises(ValueError, match="differ in frame size"):
        tile_episodes([_solid(2, 0), _solid(2, 0, size=32)], [True, False])
    with pytest.raises(ValueError, match="uint8 frames"):
        tile_episodes([np.zeros((2, 8, 8, 3), np.float32)], [True])


def test_the_writer_makes_an_mp4_or_a_gif_without_ffmpeg(tmp_path, monkeypatch):
    frames = tile_episodes([_solid(6, 50), _solid(6, 150)], [True, False])
    mp4 = write_video(frames, tmp_path / "v", fps=10)
    assert mp4.suffix == ".mp4"
    decoded = iio.imread(mp4, index=None)
    assert decoded.shape == frames.shape and np.abs(decoded.astype(int) - frames).mean() < 8
    monkeypatch.setattr(rollout_video, "_ffmpeg_available", lambda: False)
    gif = write_video(frames, tmp_path / "v", fps=10)
    assert gif.suffix == ".gif" and iio.imread(gif, index=None).shape == frames.shape


def _factory(observations):
    return functools.partial(make_env, TASK, observations=observations, image_size=(32, 32))


def _rollout(env, seed: int, steps: int = 4):
    """``steps`` steps of zero actions (``rollout`` without a policy would draw random ones)."""
    env.set_seed(seed)
    return env.rollout(steps, policy=lambda td: td.set("action", env.action_spec.zero()),
                       break_when_any_done=False)


def test_frames_re_render_the_policy_camera_at_the_viewing_size_and_leave_the_observations_alone():
    env = _consecutive_seeds_env(_factory(("agent_pos", "pixels", "intrinsics", "extrinsics")), video=(32, (5,)))
    try:
        (frames_module,) = [t for t in env.transform if isinstance(t, VideoFrames)]
        same_size = _rollout(env, 5)
        frames = env.take_video_frames()[5]
        pixels = torch.cat([same_size["pixels"][:1], same_size["next", "pixels"]]).numpy()
        assert frames.shape == (5, 32, 32, 3) and np.array_equal(frames, pixels)  # the policy's own view
        assert _rollout(env, 6)["pixels"].shape[0] == 4 and env.take_video_frames() == {}  # not a video seed
        frames_module.size = 96
        bigger = _rollout(env, 5)
        assert env.take_video_frames()[5].shape == (5, 96, 96, 3)
        assert torch.equal(bigger["next", "pixels"], same_size["next", "pixels"])  # the policy sees the same
    finally:
        env.close()


def test_the_evaluator_saves_one_tiled_video_of_the_first_episodes_upscaled_without_camera_keys(tmp_path):
    lin = torch.nn.Linear(4, 4)
    torch.nn.init.zeros_(lin.weight)
    torch.nn.init.zeros_(lin.bias)
    policy = TensorDictModule(lin, in_keys=["agent_pos"], out_keys=["action"])
    cfg = EvalConfig(episodes=3, n_envs=1, max_steps=5, video_size=64, video_episodes=2)
    with Evaluator(_factory(("agent_pos", "pixels")), cfg, out_dir=tmp_path) as ev:
        res = ev(policy, step=3)
    assert res["video"] == str(tmp_path / "video_step_00000003.mp4")
    clip = iio.imread(res["video"], index=None)
    assert clip.shape == (6, 64, 128, 3)  # 2 episodes side by side, 5 steps + the reset, 32 px upscaled to 64
    assert [e["success"] for e in res["per_episode"]] == [False] * 3
    red = np.abs(clip[:, 32, 1].astype(int) - FAILURE_RGB).max(-1)
    assert (red < 60).all()  # the failure border
