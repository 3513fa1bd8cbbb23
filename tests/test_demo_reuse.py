"""A demo request for more observations of cached episodes replays them instead of running the expert
(envs/demo_reuse.py); a replay that departs from the cache falls back to the expert with one warning."""

import json
import shutil
import warnings

import pytest
import torch

import envs.experts
from envs import demo_reuse
from envs.demos import collect_demos, demo_cache_key, demo_config

torch.set_num_threads(1)
warnings.filterwarnings("ignore", category=UserWarning)

TASK = "metaworld/reach-v3"  # success held after ~50-60 steps
COMMON = {"image_size": (32, 32), "num_points": 64, "max_episode_steps": 80}
POINTS = {**COMMON, "observations": ("agent_pos", "point_cloud")}
RGBD = {**COMMON, "observations": ("agent_pos", "point_cloud", "pixels", "depth", "intrinsics", "extrinsics")}
DEMOS = {"num_episodes": 2, "seed": 0, "stop_after_success": True, "progress": False}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("demo_reuse")


@pytest.fixture(scope="module")
def point_demos(cache):
    return collect_demos(TASK, env_kwargs=POINTS, cache_dir=cache, **DEMOS)


def _no_expert(*args, **kwargs):
    raise AssertionError("ran the expert instead of replaying the cached episodes")


def _leaves(data) -> set:
    return set(data.keys(include_nested=True, leaves_only=True))


def _copy_alone(demos, root):
    """A cache root holding only a copy of ``demos``' folder."""
    task_dir = root / demos.path.parent.name
    shutil.copytree(demos.path, task_dir / demos.path.name)
    return root


@pytest.mark.slow  # 2-3 min on the 2 loaded cores: three small collections with rendering
def test_more_observations_replay_the_cached_episodes(point_demos, cache, tmp_path, monkeypatch, capsys):
    with monkeypatch.context() as m:
        m.setattr(envs.experts, "make_expert", _no_expert)
        rgbd = collect_demos(TASK, env_kwargs=RGBD, cache_dir=cache, **{**DEMOS, "progress": True})
    assert f"replayed 2 episodes from {point_demos.path} instead of running the expert" in capsys.readouterr().out
    assert rgbd.path.name == rgbd.metadata["key"] != point_demos.path.name
    assert rgbd.metadata["replayed_from"] == point_demos.path.name
    assert rgbd.metadata["config"]["env_kwargs"]["observations"] == list(RGBD["observations"])
    for field in ("episodes", "episode_seeds", "episode_lengths", "attempts"):
        assert rgbd.metadata[field] == point_demos.metadata[field], field
    assert _leaves(rgbd.data) == _leaves(point_demos.data) | {"pixels", "depth", "intrinsics", "extrinsics"}
    for key in _leaves(point_demos.data):
        assert torch.equal(rgbd.data[key], point_demos.data[key]), key
    assert rgbd.data["pixels"].shape == (len(point_demos), 32, 32, 3)

    # the same bytes as the expert's own collection with these observations, and cached: asked again, it is read
    fresh = collect_demos(TASK, env_kwargs=RGBD, cache_dir=tmp_path, **DEMOS)
    assert fresh.path.name == rgbd.path.name and _leaves(fresh.data) == _leaves(rgbd.data)
    for key in _leaves(fresh.data):
        assert torch.equal(fresh.data[key], rgbd.data[key]), key
    with monkeypatch.context() as m:
        m.setattr(demo_reuse, "replay_in_env", _no_expert)
        m.setattr(envs.experts, "make_expert", _no_expert)
        assert collect_demos(TASK, env_kwargs=RGBD, cache_dir=cache, **DEMOS).path == rgbd.path


@pytest.mark.slow  # ~1 min on the 2 loaded cores: a replay, then the expert
def test_a_replay_that_departs_falls_back_to_the_expert(point_demos, tmp_path, monkeypatch):
    cache = _copy_alone(point_demos, tmp_path)
    asked = {**POINTS, "observations": ("agent_pos", "point_cloud", "depth")}
    replay = demo_reuse.replay_in_env

    def nudged_replay(*args, **kwargs):
        rows = replay(*args, **kwargs)
        rows["agent_pos"][3] += 1e-6
        return rows

    experts_run = []

    def counted_expert(*args, **kwargs):
        experts_run.append(args[0])
        return make_expert(*args, **kwargs)

    make_expert = envs.experts.make_expert
    monkeypatch.setattr(demo_reuse, "replay_in_env", nudged_replay)
    monkeypatch.setattr(envs.experts, "make_expert", counted_expert)
    with pytest.warns(RuntimeWarning, match=r"replaying the cached episodes .*'agent_pos' differs .*episode 0.*"
                                            r"running the expert instead") as caught:
        demos = collect_demos(TASK, env_kwargs=asked, cache_dir=cache, **DEMOS)
    assert len([w for w in caught if issubclass(w.category, RuntimeWarning)]) == 1
    assert experts_run == [TASK] and "replayed_from" not in demos.metadata
    config = demos.metadata["config"]
    assert demos.path == cache / TASK.replace("/", "__") / demo_cache_key(config)
    assert not [p for p in demos.path.parent.iterdir() if p.name.startswith(".tmp-")]
    for key in _leaves(point_demos.data):
        assert torch.equal(demos.data[key], point_demos.data[key]), key


def test_only_the_same_episodes_are_replayed(tmp_path):
    """A folder is a replay source when every config field but the observations is equal and its observations are
    a proper subset of the asked ones (the richest such one); a superset is read as it is."""
    config = demo_config(TASK, 2, 0, POINTS, 5, "v1", stop_after_success=True)

    def cached(name, **changes):
        folder = tmp_path / name
        folder.mkdir()
        kwargs = {**POINTS, **changes.pop("env_kwargs", {})}
        (folder / "metadata.json").write_text(json.dumps({"config": {**config, "env_kwargs": kwargs, **changes}}))
        return folder

    points = cached("a")
    cached("b", seed=1, env_kwargs={"observations": ("agent_pos",)})
    cached("c", env_kwargs={"image_size": [24, 24]})
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "metadata.json").write_text("{not json")
    rgbd = {**config, "env_kwargs": {**config["env_kwargs"], "observations": list(RGBD["observations"])}}
    assert demo_reuse.replay_source(tmp_path, rgbd) == points
    richer = cached("e", env_kwargs={"observations": ("agent_pos", "point_cloud", "depth")})
    assert demo_reuse.replay_source(tmp_path, rgbd) == richer
    assert demo_reuse.replay_source(tmp_path, {**rgbd, "seed": 1}) == tmp_path / "b"  # its one match
    assert demo_reuse.replay_source(tmp_path, {**rgbd, "num_episodes": 3}) is None
    assert demo_reuse.replay_source(tmp_path, config) is None  # the same observations: nothing to add
    assert demo_reuse.cached_superset(tmp_path, config) == points
    assert demo_reuse.cached_superset(tmp_path, rgbd) is None
