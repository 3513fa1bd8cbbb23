"""LeRobot datasets (envs/lerobot_demos.py): rl4d -> LeRobot v2.1 -> rl4d is exact, a video dataset decodes, a
LeRobot folder trains a recipe (``--data.source lerobot:PATH``), and bad folders are one clear error."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from envs.demos import collect_demos
from envs.lerobot_demos import export_lerobot, import_lerobot

TASK = "metaworld/reach-v3"
ENV_KW = {"observations": ("agent_pos", "point_cloud", "pixels", "depth"), "image_size": (24, 24), "num_points": 64}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    return collect_demos(TASK, 2, seed=0, env_kwargs=ENV_KW, cache_dir=tmp_path_factory.mktemp("cache"),
                         progress=False, stop_after_success=True)


def test_rl4d_to_lerobot_to_rl4d_is_exact(demos, tmp_path):
    path = export_lerobot(demos, tmp_path / "ds", fps=80)
    info = json.loads((path / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["total_episodes"] == 2
    assert info["features"]["observation.image"]["dtype"] == "image"
    assert info["features"]["observation.point_cloud"]["shape"] == [64, 6]
    assert info["total_frames"] == sum(n + 1 for n in demos.episode_lengths)
    stats = [json.loads(line) for line in (path / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    assert np.asarray(stats[0]["stats"]["observation.image"]["mean"]).shape == (3, 1, 1)
    task = json.loads((path / "meta" / "tasks.jsonl").read_text())["task"]
    assert task and task != TASK  # the task's instruction, not its id
    back = import_lerobot(path, TASK, cache_dir=tmp_path / "cache")
    assert back.episode_lengths == demos.episode_lengths
    for key in ("agent_pos", "point_cloud", "pixels", "depth", "action", "episode", "step", "is_terminal_obs"):
        a, b = demos.data.get(key), back.data.get(key)
        assert a.dtype == b.dtype and torch.equal(a, b), key


def _video_dataset(path, frames: np.ndarray, lengths, version="v2.1"):
    """A LeRobot v2.1 folder whose camera is an mp4 per episode (PyAV, H.264), state and action in parquet."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    start = 0
    features = {"observation.images.top": {"dtype": "video", "shape": list(frames.shape[1:])},
                "observation.state": {"dtype": "float32", "shape": [3]},
                "action": {"dtype": "float32", "shape": [4]}}
    (path / "meta").mkdir(parents=True)
    (path / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": version, "fps": 10, "chunks_size": 1000, "features": features,
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}))
    rng = np.random.default_rng(0)
    for e, n in enumerate(lengths):
        video = path / "videos" / "chunk-000" / "observation.images.top" / f"episode_{e:06d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(video), "w") as out:
            stream = out.add_stream("libx264", rate=10)
            stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv444p"
            stream.options = {"crf": "0"}
            for f in frames[start:start + n]:
                for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
        table = pa.table({"observation.state": pa.array(list(rng.random((n, 3), dtype=np.float32))),
                          "action": pa.array(list(rng.random((n, 4), dtype=np.float32))),
                          "episode_index": pa.array(np.full(n, e)), "frame_index": pa.array(np.arange(n))})
        file = path / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, file)
        start += n
    return path


def test_a_video_dataset_decodes_with_its_camera_as_pixels(tmp_path):
    rng = np.random.default_rng(1)
    frames = (rng.random((9, 16, 16, 3)) * 40 + np.linspace(0, 200, 16)[None, None, :, None]).astype(np.uint8)
    path = _video_dataset(tmp_path / "vid", frames, lengths=(5, 4))
    demos = import_lerobot(path, TASK, cache_dir=tmp_path / "cache")
    assert demos.episode_lengths == [4, 3] and demos.data["pixels"].shape == (9, 16, 16, 3)
    err = np.abs(demos.data["pixels"].numpy().astype(int) - frames.astype(int))
    assert err.mean() < 2.0  # lossless H.264 in yuv444; only the colour conversion rounds
    assert demos.data["agent_pos"].shape == (9, 3) and demos.data["pixels"].dtype == torch.uint8


def test_a_v3_dataset_with_episodes_sharing_one_video_file(tmp_path):
    """Codebase v3.0: episodes concatenated in one parquet and one mp4, located by meta/episodes' timestamps."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(2)
    frames = (rng.random((9, 16, 16, 3)) * 40 + np.linspace(0, 200, 16)[None, :, None, None]).astype(np.uint8)
    v2 = _video_dataset(tmp_path / "v2", frames, lengths=(9,))  # one mp4 holding all 9 frames
    path = tmp_path / "v3"
    (path / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (path / "data" / "chunk-000").mkdir(parents=True)
    (path / "videos" / "observation.images.top" / "chunk-000").mkdir(parents=True)
    (v2 / "videos" / "chunk-000" / "observation.images.top" / "episode_000000.mp4").rename(
        path / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4")
    info = json.loads((v2 / "meta" / "info.json").read_text())
    info.update(codebase_version="v3.0", data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    (path / "meta" / "info.json").write_text(json.dumps(info))
    table = pq.read_table(v2 / "data" / "chunk-000" / "episode_000000.parquet")
    table = table.set_column(table.column_names.index("episode_index"), "episode_index", pa.array([0] * 5 + [1] * 4))
    table = table.set_column(table.column_names.index("frame_index"), "frame_index",
                             pa.array([*range(5), *range(4)]))
    pq.write_table(table, path / "data" / "chunk-000" / "file-000.parquet")
    key = "videos/observation.images.top"
    pq.write_table(pa.table({"episode_index": [0, 1], f"{key}/chunk_index": [0, 0], f"{key}/file_index": [0, 0],
                             f"{key}/from_timestamp": [0.0, 0.5], f"{key}/to_timestamp": [0.5, 0.9]}),
                   path / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    demos = import_lerobot(path, TASK, cache_dir=tmp_path / "cache")
    assert demos.episode_lengths == [4, 3]
    err = np.abs(demos.data["pixels"].numpy().astype(int) - frames.astype(int))
    assert err.mean() < 2.0 and np.abs(demos.episode(1)["pixels"][0].numpy().astype(int) - frames[5]).mean() < 2.0


def test_bad_folders_are_one_clear_error(tmp_path, demos):
    cache = tmp_path / "cache"
    with pytest.raises(FileNotFoundError, match="does not exist"):
        import_lerobot(tmp_path / "nope", TASK, cache_dir=cache)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no meta/info.json"):
        import_lerobot(tmp_path / "empty", TASK, cache_dir=cache)
    path = export_lerobot(demos, tmp_path / "ds")
    with pytest.raises(KeyError, match="reads 'extrinsics' but the file has no observation.extrinsics"):
        import_lerobot(path, TASK, required=("extrinsics",), cache_dir=cache)
    with pytest.raises(KeyError, match="no feature maps to 'action'"):
        import_lerobot(path, TASK, keys={"observation.state": "agent_pos"}, cache_dir=cache)
    first = path / "data" / "chunk-000" / "episode_000001.parquet"
    import pyarrow.parquet as pq

    table = pq.read_table(first)
    pq.write_table(table.slice(1), first)  # drop frame 0 of episode 1
    with pytest.raises(ValueError, match="frame_index does not count"):
        import_lerobot(path, TASK, cache_dir=cache)


@pytest.mark.slow
def test_a_lerobot_folder_trains_the_dp3_recipe(demos, tmp_path, rl4d_cache):
    from recipes import dp3_metaworld

    path = export_lerobot(demos, tmp_path / "ds")
    result = dp3_metaworld.main([
        "--run_dir", str(tmp_path / "run"), "--data.source", f"lerobot:{path}", "--data.num_points", "64",
        "--task", "reach-v3", "--data.image_size", "24", "24", "--train.steps", "2", "--train.warmup_steps", "1",
        "--train.batch_size", "4", "--train.eval_every", "0", "--train.checkpoint_every", "2",
        "--train.progress_bar", "False", "--eval.episodes", "1", "--eval.best_k", "1", "--eval.max_steps", "6",
        "--wandb.mode", "disabled"])
    assert result["runs"][0]["final_step"] == 2
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["data"]["source"] == f"lerobot:{path}"
