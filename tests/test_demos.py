"""Demonstrations: layout, disk round trip in a fresh process, determinism, cache reuse, corruption, replay."""

import itertools
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from _faults import full_disk_at

from agents.training.user_errors import is_run_failure, is_user_error
from envs import demo_collection, demos
from envs.demos import DemoDataset, collect_demos, replay_episode
from envs.window_sampler import WindowSampler

torch.set_num_threads(1)
warnings.filterwarnings("ignore", category=UserWarning)

TASK = "metaworld/button-press-v3"  # first success ~step 60, then held
STEPS = 75
STATE_KWARGS = {"observations": ("agent_pos",), "max_episode_steps": STEPS}
RENDER_KWARGS = {
    "observations": ("agent_pos", "pixels", "point_cloud"),
    "image_size": (32, 32),
    "num_points": 64,
    "max_episode_steps": STEPS,
}
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("demo_cache")


@pytest.fixture(scope="module")
def state_demos(cache):
    return collect_demos(TASK, 2, seed=0, env_kwargs=STATE_KWARGS, cache_dir=cache, progress=False)


def test_layout_follows_the_conventions(state_demos):
    ds = state_demos
    d = ds.data
    assert len(ds) == 2 * (STEPS + 1) and ds.episode_lengths == [STEPS, STEPS]
    assert d["episode"].tolist() == [0] * (STEPS + 1) + [1] * (STEPS + 1)
    assert d["step"].tolist() == list(range(STEPS + 1)) * 2
    term = d["is_terminal_obs"].reshape(-1)
    assert term.nonzero().reshape(-1).tolist() == [STEPS, 2 * STEPS + 1]
    assert (d["action"][term] == 0).all() and (d["reward"][term] == 0).all()
    assert d["action"].shape == (len(ds), 4) and d["agent_pos"].shape == (len(ds), 4)
    assert d["success"].dtype == torch.bool
    ep = ds.episode(0)
    assert not ep["success"][0] and ep["success"][-1]  # success reached by the actions, stored on o_{t+1}
    meta = ds.metadata
    assert meta["config"]["task"] == TASK and meta["attempts"] == 2 and len(meta["episode_seeds"]) == 2
    assert all(e["longest_success_run"] >= 5 for e in meta["episodes"])
    # the sampler reads it directly
    batch = WindowSampler(ds, n_obs_steps=2, horizon=8, keys=("agent_pos",), batch_size=4).sample()
    assert batch["obs", "agent_pos"].shape == (4, 2, 4) and batch["action"].shape == (4, 8, 4)
    assert len(ds.replay_buffer(batch_size=3).sample()) == 3


def test_next_observation_is_the_next_row(state_demos):
    """Re-running the stored actions from the stored seed reproduces every row (incl. the final observation)."""
    ds = state_demos
    rows = replay_episode(TASK, ds.episode_seeds[1], ds.actions(1), env_kwargs=STATE_KWARGS)
    ep = ds.episode(1)
    assert torch.equal(rows["agent_pos"], ep["agent_pos"])
    assert torch.equal(rows["success"], ep["success"])
    assert torch.equal(rows["reward"], ep["reward"])


def test_episodes_are_cut_at_trajectory_ids_and_joined_across_collector_batches():
    """Episodes shorter than a collector batch (CartPole under random actions ends after ~20 steps) come out whole,
    in order: each is exactly the rows of one trajectory id of the concatenated stream."""
    from torchrl.collectors import Collector
    from torchrl.envs import GymEnv

    torch.manual_seed(0)
    env = GymEnv("CartPole-v1")
    env.set_seed(0)
    collector = Collector(env, None, frames_per_batch=32, total_frames=320)
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    episodes = list(demo_collection._iter_episodes(batches))

    stream = torch.cat(batches, 0)
    ids = stream["collector", "traj_ids"]
    finished = ids[stream["next", "done"].reshape(-1)].tolist()  # ids of the trajectories that ended, in order
    assert len(episodes) == len(finished) >= 8
    for episode, traj_id in zip(episodes, finished):
        expected = stream[ids == traj_id]
        assert set(episode.keys(True, True)) == set(expected.keys(True, True))
        for key in expected.keys(True, True):
            assert torch.equal(episode[key], expected[key]), key
    per_batch = [set(b["collector", "traj_ids"].tolist()) for b in batches]
    assert any(len(ids_in) >= 3 for ids_in in per_batch)  # several episodes in one batch
    assert any(a & b for a, b in itertools.pairwise(per_batch))  # and one that spans two batches


def test_cache_reuse_does_not_recollect(state_demos, cache, monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("collected again instead of reusing the cache")

    monkeypatch.setattr(demo_collection, "_collect_into", boom)
    again = collect_demos(TASK, 2, seed=0, env_kwargs=STATE_KWARGS, cache_dir=cache, progress=False)
    assert again.path == state_demos.path
    with pytest.raises(AssertionError, match="collected again"):  # a different key does collect
        collect_demos(TASK, 2, seed=1, env_kwargs=STATE_KWARGS, cache_dir=cache, progress=False)


def test_same_seed_same_demos_in_another_cache_and_env_var(state_demos, rl4d_cache):
    other = collect_demos(TASK, 2, seed=0, env_kwargs=STATE_KWARGS, progress=False)
    assert other.path.is_relative_to(rl4d_cache / "demos")
    assert other.path.name == state_demos.path.name  # same key
    assert (other.data == state_demos.data).all()


def test_round_trip_in_a_fresh_process(state_demos):
    code = (
        "import sys, torch; from envs.demos import DemoDataset; "
        "ds = DemoDataset.load(sys.argv[1]); "
        "print(len(ds), ds.num_episodes, float(ds.data['action'].sum()), ds.episode_seeds[1])"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", code, str(state_demos.path)],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    n, eps, total, seed = out.stdout.split()[-4:]
    assert int(n) == len(state_demos) and int(eps) == 2 and int(seed) == state_demos.episode_seeds[1]
    assert float(total) == pytest.approx(float(state_demos.data["action"].sum()), rel=1e-6)


def _copy(ds, tmp_path):
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(ds.path, dst)
    return dst


def test_corrupt_caches_give_clear_errors(state_demos, tmp_path):
    path = _copy(state_demos, tmp_path)
    DemoDataset.load(path)  # the copy itself is fine
    action_file = path / "storage" / "action.memmap"
    raw = action_file.read_bytes()
    action_file.write_bytes(raw[: len(raw) // 2])  # truncated
    with pytest.raises(ValueError, match=r"action\.memmap.*truncated.*rebuild=True"):
        DemoDataset.load(path)
    garbled = bytearray(raw)
    garbled[8:16] = b"\x7f" * 8  # same size, wrong values
    action_file.write_bytes(bytes(garbled))
    with pytest.raises(ValueError, match="checksum"):
        DemoDataset.load(path)
    action_file.unlink()
    with pytest.raises(FileNotFoundError, match=r"action\.memmap is missing"):
        DemoDataset.load(path)
    (path / "metadata.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"metadata\.json is unreadable"):
        DemoDataset.load(path)
    (path / "metadata.json").unlink()
    with pytest.raises(FileNotFoundError, match="metadata"):
        DemoDataset.load(path)


def test_corrupt_cache_is_never_overwritten_silently_and_rebuild_fixes_it(tmp_path):
    kwargs = {
        "env_kwargs": {**STATE_KWARGS, "max_episode_steps": 65},
        "cache_dir": tmp_path,
        "progress": False,
    }
    ds = collect_demos(TASK, 1, seed=3, **kwargs)
    meta = json.loads((ds.path / "metadata.json").read_text())
    (ds.path / "storage" / "step.memmap").write_bytes(b"")
    with pytest.raises(ValueError, match="step.memmap"):
        collect_demos(TASK, 1, seed=3, **kwargs)
    fixed = collect_demos(TASK, 1, seed=3, rebuild=True, **kwargs)
    assert fixed.path == ds.path and fixed.metadata["checksum"] == meta["checksum"]
    assert not [p for p in ds.path.parent.iterdir() if p.name.startswith(".")]  # no temp folders left


def test_not_enough_successes_raises_with_counts(tmp_path):
    with pytest.raises(RuntimeError, match="only 0 of 2 expert episodes succeeded"):
        collect_demos(
            TASK,
            1,
            seed=0,
            env_kwargs={**STATE_KWARGS, "max_episode_steps": 30},
            cache_dir=tmp_path,
            max_attempts=2,
            progress=False,
        )
    task_dir = tmp_path / TASK.replace("/", "__")
    assert not task_dir.exists() or not list(task_dir.iterdir())  # nothing half-written


def test_default_attempts_follow_the_experts_reliability(tmp_path, monkeypatch):
    """Without max_attempts, collection tries ``attempts_per_demo`` episodes per demo (the pen's MPC asks for more)."""
    from envs.experts.adroit import PenMpcExpert
    from envs.experts.base import Controller

    assert PenMpcExpert.attempts_per_demo > Controller.attempts_per_demo == 3
    monkeypatch.setattr(Controller, "attempts_per_demo", 2)
    with pytest.raises(RuntimeError, match="only 0 of 2 expert episodes succeeded"):
        collect_demos(TASK, 1, seed=0, env_kwargs={**STATE_KWARGS, "max_episode_steps": 30}, cache_dir=tmp_path,
                      progress=False)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="num_episodes"):
        collect_demos(TASK, 0, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="seed"):
        collect_demos(TASK, 1, env_kwargs={"seed": 3}, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="max_attempts"):
        collect_demos(TASK, 3, max_attempts=2, cache_dir=tmp_path)


def test_rendered_demos_replay_to_identical_observations(tmp_path):
    """Pixels and point clouds are stored per row and re-render exactly from (seed, actions)."""
    ds = collect_demos(TASK, 1, seed=0, env_kwargs=RENDER_KWARGS, cache_dir=tmp_path, progress=False)
    assert ds.data["pixels"].shape == (STEPS + 1, 32, 32, 3) and ds.data["pixels"].dtype == torch.uint8
    assert ds.data["point_cloud"].shape == (STEPS + 1, 64, 6)
    rows = ds.replay(0)
    ep = ds.episode(0)
    for key in ("pixels", "point_cloud", "agent_pos"):
        assert torch.equal(rows[key], ep[key].as_subclass(torch.Tensor)), key


def test_a_cached_superset_of_observations_serves_a_subset(tmp_path, monkeypatch):
    """The same episodes with fewer observations reuse the richer cached set instead of running the expert again,
    and its columns equal a fresh collection's; any other difference (image size) still collects."""
    full = collect_demos(TASK, 1, seed=0, env_kwargs=RENDER_KWARGS, cache_dir=tmp_path, progress=False)
    subset = {**RENDER_KWARGS, "observations": ("point_cloud", "agent_pos")}

    def boom(*args, **kwargs):
        raise AssertionError("collected again instead of reusing the superset")

    with monkeypatch.context() as m:
        m.setattr(demo_collection, "_collect_into", boom)
        reused = collect_demos(TASK, 1, seed=0, env_kwargs=subset, cache_dir=tmp_path, progress=False)
        assert reused.path == full.path
        with pytest.raises(AssertionError, match="collected again"):
            collect_demos(TASK, 1, seed=0, env_kwargs={**subset, "image_size": (24, 24)}, cache_dir=tmp_path,
                          progress=False)
    fresh = collect_demos(TASK, 1, seed=0, env_kwargs=subset, cache_dir=tmp_path / "fresh", progress=False)
    for key in ("point_cloud", "agent_pos", "action", "success"):
        assert torch.equal(fresh.data[key], reused.data[key]), key


def test_stop_after_success_ends_episodes_once_success_is_held(state_demos, tmp_path):
    ds = collect_demos(
        TASK,
        1,
        seed=0,
        env_kwargs=STATE_KWARGS,
        cache_dir=tmp_path,
        progress=False,
        stop_after_success=True,
        min_success_steps=4,
    )
    full = state_demos.episode(0)  # same seed, same first episode, not truncated
    first = state_demos.metadata["episodes"][0]["first_success_step"]
    L = ds.episode_lengths[0]
    assert L == first + 3 < STEPS  # success first seen after `first` actions, held for 4 observations
    ep = ds.episode(0)
    assert ep["success"].reshape(-1)[-4:].all() and not ep["success"].reshape(-1)[-5]
    assert torch.equal(ep["action"][:-1], full["action"][:L])
    assert torch.equal(ep["agent_pos"], full["agent_pos"][: L + 1])
    assert ds.path.name != state_demos.path.name


def test_execution_noise_labels_clean_actions_and_replays_exactly(state_demos, tmp_path):
    """DART demos: the env executes noisy actions, ``action`` keeps the expert's clean label, replaying the
    executed actions reproduces the stored observations, and the noise is part of the cache key."""
    noisy = collect_demos(TASK, 1, seed=0, env_kwargs=STATE_KWARGS, cache_dir=tmp_path, progress=False,
                          action_noise=0.1, max_attempts=10)
    ep = noisy.episode(0)
    executed = ep.get(demos.EXECUTED_ACTION)[:-1]
    gap = (executed - ep.get("action")[:-1]).abs()
    assert 0.02 < float(gap.mean()) < 0.12  # noise of std 0.1, clipped to [-1, 1]
    torch.testing.assert_close(noisy.actions(0), executed.as_subclass(torch.Tensor))
    replayed = noisy.replay(0)
    torch.testing.assert_close(replayed.get("agent_pos"), ep.get("agent_pos").as_subclass(torch.Tensor))
    assert noisy.path != state_demos.path and noisy.metadata["config"]["action_noise"] == 0.1
    assert "action_noise" not in state_demos.metadata["config"]  # noise-free keys are unchanged
    again = collect_demos(TASK, 1, seed=0, env_kwargs=STATE_KWARGS, cache_dir=tmp_path / "again", progress=False,
                          action_noise=0.1, max_attempts=10)
    torch.testing.assert_close(again.episode(0).get("action"), ep.get("action"))  # seeded per episode
    with pytest.raises(ValueError, match="action_noise"):
        collect_demos(TASK, 1, cache_dir=tmp_path, action_noise=-0.1)


def test_every_column_is_checksummed(state_demos, tmp_path):
    """An observation overwritten with 1e6 at the same file size (not only episode/step/action) is caught."""
    path = _copy(state_demos, tmp_path)
    meta = json.loads((path / "metadata.json").read_text())
    assert set(meta["column_checksums"]) == set(meta["columns"])
    pos_file = path / "storage" / "agent_pos.memmap"
    size = pos_file.stat().st_size
    pos_file.write_bytes(torch.full((size // 4,), 1e6, dtype=torch.float32).numpy().tobytes())
    with pytest.raises(ValueError, match=r"column\(s\) \['agent_pos'\] do not match.*--data\.rebuild True") as e:
        DemoDataset.load(path)
    assert is_user_error(e.value)  # a recipe prints it as one line, exit 2
    legacy = {k: v for k, v in meta.items() if k != "column_checksums"}  # a cache written before this check
    (path / "metadata.json").write_text(json.dumps(legacy))
    assert len(DemoDataset.load(path)) == len(state_demos)  # checked as before: episode, step and action


def test_a_killed_collections_temp_folder_is_removed_and_failures_leave_no_folder(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    task_dir = tmp_path / TASK.replace("/", "__")
    stale = task_dir / f".tmp-0123456789abcdef-{child.pid}-deadbeef"
    (stale / "storage").mkdir(parents=True)
    live = task_dir / f".tmp-0123456789abcdef-{os.getpid()}-cafef00d"
    live.mkdir()
    collect_demos(TASK, 1, seed=3, env_kwargs={**STATE_KWARGS, "max_episode_steps": 65}, cache_dir=tmp_path,
                  progress=False)
    assert not stale.exists() and live.exists()
    with pytest.raises(Exception, match="hammr"):
        collect_demos("metaworld/hammr", 1, cache_dir=tmp_path / "other", progress=False)
    assert not (tmp_path / "other" / "metaworld__hammr").exists()


def test_a_full_disk_while_caching_demos_leaves_nothing_and_says_so(tmp_path, monkeypatch):
    kwargs = {"seed": 3, "env_kwargs": {**STATE_KWARGS, "max_episode_steps": 65}, "cache_dir": tmp_path,
              "progress": False}
    full_disk_at("metadata.json", monkeypatch)
    with pytest.raises(OSError, match=r"the disk is full: could not write the demo cache .*nothing was cached") as e:
        collect_demos(TASK, 1, **kwargs)
    assert is_run_failure(e.value)  # a recipe prints it as one line, exit 1
    assert not (tmp_path / TASK.replace("/", "__")).exists()  # no torn folder, no temp folder
    monkeypatch.undo()
    assert collect_demos(TASK, 1, **kwargs).num_episodes == 1


def test_a_cache_deleted_during_the_collection_is_one_clear_error(tmp_path, monkeypatch):
    import shutil

    real = demo_collection._collect_into

    def collect_then_delete_the_cache(tmp, *args, **kwargs):
        metadata = real(tmp, *args, **kwargs)
        shutil.rmtree(tmp_path / "cache")  # the user removes the cache while the expert runs
        return metadata

    monkeypatch.setattr(demo_collection, "_collect_into", collect_then_delete_the_cache)
    with pytest.raises(FileNotFoundError, match=r"was deleted during the collection .*nothing was cached, run again") as e:
        collect_demos(TASK, 1, seed=3, env_kwargs={**STATE_KWARGS, "max_episode_steps": 65},
                      cache_dir=tmp_path / "cache", progress=False)
    assert is_user_error(e.value)  # a recipe prints it as one line, exit 2
