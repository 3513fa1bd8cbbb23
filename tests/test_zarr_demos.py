"""DP3 / Diffusion Policy zarr buffers (envs/zarr_demos.py): rl4d -> zarr -> rl4d is exact, a DP3-layout file
trains a recipe (``--data.source zarr:PATH``), and bad files are one clear error naming the key."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import zarr

from envs.demos import collect_demos
from envs.zarr_demos import export_zarr, import_zarr, zarr_source_path

TASK = "metaworld/reach-v3"
ENV_KW = {"observations": ("agent_pos", "point_cloud", "pixels", "depth"), "image_size": (24, 24), "num_points": 64}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    return collect_demos(TASK, 2, seed=0, env_kwargs=ENV_KW, cache_dir=cache, progress=False,
                         stop_after_success=True)


def test_rl4d_to_zarr_to_rl4d_is_exact(demos, tmp_path):
    path = export_zarr(demos, tmp_path / "demos.zarr")
    root = zarr.open_group(str(path), mode="r")
    assert sorted(root["data"]) == ["action", "depth", "img", "point_cloud", "state"]  # DP3's names
    assert list(root["meta"]["episode_ends"][:]) == list(np.cumsum([n + 1 for n in demos.episode_lengths]))
    back = import_zarr(path, TASK, cache_dir=tmp_path / "cache", max_episode_steps=500)
    assert back.episode_lengths == demos.episode_lengths
    for key in ("agent_pos", "point_cloud", "pixels", "depth", "action", "episode", "step", "is_terminal_obs"):
        a, b = demos.data.get(key), back.data.get(key)
        assert a.dtype == b.dtype and torch.equal(a, b), key
    torch.testing.assert_close(back.data["episode_progress"][:, 0], back.data["step"].float() / 500)
    # cached: a second import opens the same folder, and an edited file is imported again
    assert import_zarr(path, TASK, cache_dir=tmp_path / "cache", max_episode_steps=500).path == back.path
    root = zarr.open_group(str(path), mode="r+")
    root["data"]["action"][0] = root["data"]["action"][0] + 0.5
    again = import_zarr(path, TASK, cache_dir=tmp_path / "cache", max_episode_steps=500)
    assert again.path != back.path and not torch.equal(again.data["action"][0], back.data["action"][0])


def _dp3_file(path, frames=(5, 4), drop=(), ends=None, nan=False):
    """A buffer as DP3's ReplayBuffer writes it (state/point_cloud/action float32, img uint8)."""
    total = sum(frames)
    root = zarr.open_group(str(path), mode="w")
    data, meta = root.create_group("data"), root.create_group("meta")
    arrays = {"state": np.random.rand(total, 4).astype(np.float32),
              "point_cloud": np.random.rand(total, 64, 6).astype(np.float32),
              "action": np.random.rand(total, 4).astype(np.float32)}
    if nan:
        arrays["state"][2, 1] = np.nan
    for name, value in arrays.items():
        if name not in drop:
            data.create_dataset(name, data=value)
    meta.create_dataset("episode_ends", data=np.asarray(ends if ends is not None else np.cumsum(frames)))
    return path


def test_bad_buffers_are_one_clear_error_naming_the_key(tmp_path):
    cache = tmp_path / "cache"
    with pytest.raises(KeyError, match="reads 'point_cloud' but the file has no data/point_cloud"):
        import_zarr(_dp3_file(tmp_path / "a.zarr", drop=("point_cloud",)), TASK, required=("point_cloud",),
                    cache_dir=cache)
    with pytest.raises(KeyError, match="no data/ array maps to 'action'"):
        import_zarr(_dp3_file(tmp_path / "b.zarr", drop=("action",)), TASK, cache_dir=cache)
    with pytest.raises(ValueError, match="episodes end at frame 7 but the data holds 9 frames"):
        import_zarr(_dp3_file(tmp_path / "c.zarr", ends=[3, 7]), TASK, cache_dir=cache)
    with pytest.raises(ValueError, match="episode 1 has 1 frames"):
        import_zarr(_dp3_file(tmp_path / "d.zarr", frames=(8, 1)), TASK, cache_dir=cache)
    with pytest.raises(ValueError, match="'agent_pos' holds NaN"):
        import_zarr(_dp3_file(tmp_path / "e.zarr", nan=True), TASK, cache_dir=cache)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        import_zarr(tmp_path / "missing.zarr", TASK, cache_dir=cache)
    with pytest.raises(ValueError, match="'expert' or one of"):
        zarr_source_path("hdf5:x")
    assert not any(p.name.startswith(".tmp") for p in cache.rglob("*"))  # nothing half-written was left


@pytest.mark.slow
def test_a_dp3_zarr_trains_the_dp3_recipe(demos, tmp_path, capsys, rl4d_cache):
    """The recipe trains on an exported buffer with DP3's key names; a file that does not fit is one exit-2 line."""
    from agents.training.user_errors import run_cli
    from recipes import dp3_metaworld

    path = export_zarr(demos, tmp_path / "dp3.zarr")
    tiny = ["--task", "reach-v3", "--data.image_size", "24", "24", "--train.steps", "2", "--train.warmup_steps", "1",
            "--train.batch_size", "4", "--train.eval_every", "0", "--train.checkpoint_every", "2",
            "--train.progress_bar", "False", "--eval.episodes", "1", "--eval.best_k", "1", "--eval.max_steps", "6",
            "--wandb.mode", "disabled"]
    result = dp3_metaworld.main(["--run_dir", str(tmp_path / "run"), "--data.source", f"zarr:{path}",
                                 "--data.num_points", "64", *tiny])
    assert result["runs"][0]["final_step"] == 2
    with pytest.raises(SystemExit) as exit_info:
        run_cli(dp3_metaworld.main, ["--run_dir", str(tmp_path / "run2"), "--data.source", f"zarr:{path}",
                                     "--data.num_points", "128", *tiny])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "'point_cloud' is (64, 6) per frame" in err and "--data.num_points" in err
    assert not (tmp_path / "run2").exists()
