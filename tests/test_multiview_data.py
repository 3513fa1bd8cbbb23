"""Multi-view pretraining data: shapes, determinism, geometric consistency of the stored matrices, equality with
``make_env``'s rendering, cache reuse and corruption errors, camera-range validation (real sim + renderer, tiny)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from common.camera_geometry import backproject_depth, project_points
from envs import CameraSpec, get_task, make_env
from envs.demos import collect_demos
from envs.multiview_data import (
    CameraRanges,
    MultiViewDataset,
    MultiViewRenderer,
    build_multiview_dataset,
    default_camera_ranges,
    sample_camera_poses,
)

TASK = "metaworld/reach-v3"
SIZE = (40, 40)
ARGS = {"num_states": 4, "views_per_state": 4, "image_size": SIZE, "seed": 3, "progress": False}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mvcache")


@pytest.fixture(scope="module")
def demos(cache):
    return collect_demos(
        TASK,
        num_episodes=2,
        seed=0,
        env_kwargs={"observations": ("agent_pos",)},
        cache_dir=cache,
        progress=False,
    )


@pytest.fixture(scope="module")
def dataset(cache, demos) -> MultiViewDataset:
    return build_multiview_dataset(TASK, demos=demos, cache_dir=cache, **ARGS)


def test_shapes_dtypes_batch_and_split(dataset):
    td = dataset.tensors
    s, v, (h, w) = 4, 4, SIZE
    assert len(dataset) == s and tuple(td.batch_size) == (s, v)
    assert td["rgb"].dtype == torch.uint8 and tuple(td["rgb"].shape) == (s, v, h, w, 3)
    assert td["depth"].dtype == torch.float32 and tuple(td["depth"].shape) == (s, v, h, w)
    assert tuple(td["intrinsics"].shape) == (s, v, 3, 3) and tuple(td["extrinsics"].shape) == (s, v, 4, 4)
    assert td["episode"].dtype == torch.int64 and td["step"].dtype == torch.int64
    assert (td["depth"] > 0).float().mean() > 0.5  # the scene fills the views
    assert td["rgb"].float().std() > 10  # not blank images
    rot = td["extrinsics"][..., :3, :3]
    assert torch.allclose(rot.transpose(-1, -2) @ rot, torch.eye(3).expand_as(rot), atol=1e-5)
    # cameras look at the target: the optical axis passes through it; elevation within range
    target = torch.tensor(dataset.metadata["generation"]["target"], dtype=torch.float32)
    offset = target - td["extrinsics"][..., :3, 3]
    cos = (offset / offset.norm(dim=-1, keepdim=True) * td["extrinsics"][..., :3, 2]).sum(-1)
    assert torch.allclose(cos, torch.ones_like(cos), atol=1e-5)
    elev = torch.rad2deg(torch.asin(-offset[..., 2] / offset.norm(dim=-1)))
    assert elev.min() >= 15 - 1e-3 and elev.max() <= 60 + 1e-3
    assert td["extrinsics"][..., 2, 1].max() < 0  # upright: image 'down' points down in the world
    batch = dataset.sample_batch(5, torch.Generator().manual_seed(0), num_views=3)
    assert tuple(batch["rgb"].shape) == (5, 3, 3, h, w) and batch["rgb"].dtype == torch.uint8
    assert tuple(batch["depth"].shape) == (5, 3, h, w) and tuple(batch["extrinsics"].shape) == (5, 3, 4, 4)
    train, hold = dataset.split(0.5, seed=0)
    assert len(train) + len(hold) == len(dataset) and not set(train.episodes) & set(hold.episodes)
    assert set(train.sample_batch(8)["episode"].flatten().tolist()) <= set(train.episodes)


def test_deterministic_given_seed(dataset, demos, tmp_path):
    again = build_multiview_dataset(TASK, demos=demos, cache_dir=tmp_path, **ARGS)
    assert again.path != dataset.path
    for key in ("rgb", "depth", "extrinsics", "intrinsics", "episode", "step"):
        assert torch.equal(again.tensors[key], dataset.tensors[key]), key
    other = build_multiview_dataset(TASK, demos=demos, cache_dir=tmp_path, **{**ARGS, "seed": 4})
    assert not torch.equal(other.tensors["extrinsics"], dataset.tensors["extrinsics"])
    g = torch.Generator().manual_seed(1)
    b1 = dataset.sample_batch(4, g)
    b2 = dataset.sample_batch(4, torch.Generator().manual_seed(1))
    assert torch.equal(b1["rgb"], b2["rgb"])


def _depth_at(depth: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """z-depth of ``depth [H, W]`` at continuous pixel coords ``uv [P, 2]``: bilinear in 1/depth (exact on planes,
    which nearest-pixel lookups are not at these sizes: a pixel spans cm on an oblique table); NaN where a
    neighbour is invalid or the four neighbours straddle a depth step."""
    h, w = depth.shape
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = x.floor().long(), y.floor().long()
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0 = x0.clamp(0, w - 2), y0.clamp(0, h - 2)
    n = torch.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], -1)
    ok &= (n > 0).all(-1) & (n.max(-1).values < 1.03 * n.min(-1).values)
    inv = 1.0 / n.clamp_min(1e-6)
    fx, fy = x - x0, y - y0
    val = (
        inv[:, 0] * (1 - fx) * (1 - fy)
        + inv[:, 1] * fx * (1 - fy)
        + inv[:, 2] * (1 - fx) * fy
        + inv[:, 3] * fx * fy
    )
    return torch.where(ok, 1.0 / val, torch.nan)


def _reprojection_errors(depth, k, pose, src: int, dst: int) -> torch.Tensor:
    """``z_projected - depth_dst`` for view ``src``'s points that land on smooth valid pixels of view ``dst``."""
    d = depth[src].reshape(-1)
    pts = backproject_depth(depth[src], k[src], pose[src]).reshape(-1, 3)[
        (d > 0) & (d < 10.0)
    ]  # not the far floor
    uv, z = project_points(pts, k[dst], pose[dst])
    seen = _depth_at(depth[dst], uv)
    ok = (z > 0) & ~seen.isnan()
    return z[ok] - seen[ok]


def test_views_are_geometrically_consistent(dataset):
    """Back-project view 0, project into the other views: where visible, the depth there agrees to < 1 mm, and
    hardly any point lands in front of what the other view sees (which wrong matrices would produce)."""
    td = dataset.tensors
    fractions = []
    for s in range(len(dataset)):
        depth, k, pose = td["depth"][s].clone(), td["intrinsics"][s].clone(), td["extrinsics"][s].clone()
        for v in range(1, depth.shape[0]):
            diff = _reprojection_errors(depth, k, pose, 0, v)
            if diff.numel() < 50:  # too little overlap between these two views
                continue
            # in front of view v's surface is impossible (up to interpolation on curved, thin parts at 40x40)
            assert (diff < -0.02).float().mean() < 0.05, (s, v)
            visible = diff.abs() < 0.005  # the rest is occluded in view v (diff > 0)
            if visible.sum() >= 20:
                assert diff[visible].abs().median() < 1e-3, (s, v)
                fractions.append(visible.float().mean())
    assert len(fractions) >= 6 and torch.stack(fractions).mean() > 0.3, fractions
    # negative control: the same check fails for an extrinsic off by 5 cm along the viewing axis
    depth, k, pose = td["depth"][0].clone(), td["intrinsics"][0].clone(), td["extrinsics"][0].clone()
    pose[1, :3, 3] += 0.05 * pose[1, :3, 2]
    diff = _reprojection_errors(depth, k, pose, 0, 1)
    assert (diff.abs() < 0.005).float().mean() < 0.2 and (diff < -0.02).float().mean() > 0.05


def test_matches_make_env_rendering(dataset, demos):
    """The default pose renders exactly make_env's observation; a stored random view equals make_env with that
    pose as a camera override, replayed to the same state."""
    env = make_env(
        TASK, image_size=SIZE, observations=("pixels", "depth", "intrinsics", "extrinsics"), seed=0
    )
    try:
        env.base_env.set_next_episode_seed(demos.episode_seeds[0])
        obs = env.reset()
        renderer = MultiViewRenderer(env, SIZE)
        pose = renderer.default_pose()
        assert np.allclose(pose, obs["extrinsics"].numpy())
        rgb, depth = renderer.render(pose[None])
        renderer.close()
        assert np.array_equal(rgb[0], obs["pixels"].numpy())
        assert np.array_equal(depth[0], obs["depth"].numpy())
        assert np.allclose(renderer.intrinsics, obs["intrinsics"].numpy())
    finally:
        env.close()
    td = dataset.tensors
    s = int(torch.argmin(td["step"][:, 0]))
    e, t = int(td["episode"][s, 0]), int(td["step"][s, 0])
    pose = td["extrinsics"][s, 1].clone().numpy()
    cam = CameraSpec(name=get_task(TASK).default_camera, pose=pose)
    env = make_env(TASK, cameras=cam, image_size=SIZE, observations=("pixels", "depth", "extrinsics"), seed=0)
    try:
        env.base_env.set_next_episode_seed(demos.episode_seeds[e])
        obs = env.reset()
        for a in demos.actions(e)[:t]:
            obs.set("action", a)
            obs = env.step(obs)["next"]
        assert np.allclose(obs["extrinsics"].numpy(), pose, atol=1e-6)
        assert torch.equal(obs["pixels"], td["rgb"][s, 1].clone())
        assert torch.equal(obs["depth"], td["depth"][s, 1].clone())
    finally:
        env.close()


def test_cache_reuse_and_corruption(dataset, demos, cache, tmp_path):
    again = build_multiview_dataset(TASK, demos=demos, cache_dir=cache, **ARGS)
    assert again.path == dataset.path and again.metadata["created"] == dataset.metadata["created"]
    meta = json.loads((dataset.path / "metadata.json").read_text())
    assert (
        meta["config"]["views_per_state"] == 4
        and meta["num_states"] == 4
        and "views_per_s" in meta["generation"]
    )
    # a different size is a different key
    bigger = build_multiview_dataset(
        TASK, demos=demos, cache_dir=tmp_path, **{**ARGS, "image_size": (24, 32)}
    )
    assert bigger.path.name != dataset.path.name and bigger.image_size == (24, 32)

    root = tmp_path / "corrupt"
    shutil.copytree(cache, root)
    folder = root / dataset.path.parent.name / dataset.path.name
    rgb_file = folder / "storage" / meta["columns"]["rgb"]["file"]
    with open(rgb_file, "r+b") as f:
        f.truncate(100)
    with pytest.raises(ValueError, match=r"rgb.*truncated.*rebuild=True"):
        build_multiview_dataset(TASK, demos=demos, cache_dir=root, **ARGS)
    rebuilt = build_multiview_dataset(TASK, demos=demos, cache_dir=root, rebuild=True, **ARGS)
    assert torch.equal(rebuilt.tensors["rgb"], dataset.tensors["rgb"])
    ext_file = folder / "storage" / meta["columns"]["extrinsics"]["file"]
    raw = bytearray(ext_file.read_bytes())
    raw[:16] = b"\x01" * 16
    ext_file.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="checksum"):
        MultiViewDataset.load(folder)
    (folder / "metadata.json").write_text("{not json")
    with pytest.raises(ValueError, match="metadata.json.*unreadable"):
        MultiViewDataset.load(folder)
    (folder / "metadata.json").unlink()
    with pytest.raises(FileNotFoundError, match="metadata.json"):
        MultiViewDataset.load(folder)


def test_every_column_is_checksummed(dataset, tmp_path):
    """A later state's depth overwritten at the same file size (beyond what the old checksum covered) is caught."""
    from agents.training.user_errors import is_user_error

    folder = tmp_path / "copy"
    shutil.copytree(dataset.path, folder)
    meta = json.loads((folder / "metadata.json").read_text())
    assert set(meta["column_checksums"]) == set(meta["columns"])
    depth_file = folder / "storage" / meta["columns"]["depth"]["file"]
    raw = bytearray(depth_file.read_bytes())
    raw[-64:] = np.full(16, 1e6, dtype=np.float32).tobytes()  # the last state's last view
    depth_file.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=r"column\(s\) \['depth'\] do not match.*--data\.rebuild True") as e:
        MultiViewDataset.load(folder)
    assert is_user_error(e.value)
    legacy = {k: v for k, v in meta.items() if k != "column_checksums"}  # a folder written before this check
    (folder / "metadata.json").write_text(json.dumps(legacy))
    assert len(MultiViewDataset.load(folder)) == len(dataset)  # checked as before (the first state only)


def test_a_full_disk_while_caching_views_leaves_nothing_and_says_so(demos, tmp_path, monkeypatch):
    from _faults import full_disk_at

    from agents.training.user_errors import is_run_failure

    full_disk_at("metadata.json", monkeypatch)
    with pytest.raises(OSError, match=r"the disk is full: could not write the multi-view cache .*nothing") as e:
        build_multiview_dataset(TASK, demos=demos, cache_dir=tmp_path, **ARGS)
    assert is_run_failure(e.value)
    assert not any((tmp_path / TASK.replace("/", "__")).iterdir())  # no torn folder, no temp folder
    monkeypatch.undo()
    assert len(build_multiview_dataset(TASK, demos=demos, cache_dir=tmp_path, **ARGS)) == ARGS["num_states"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"elevation_deg": (10, 90)}, "elevation"),
        ({"elevation_deg": (-90, 10)}, "elevation"),
        ({"distance_scale": (0.0, 1.0)}, "distance_scale"),
        ({"distance_scale": (1.5, 0.8)}, "lo <= hi"),
        ({"azimuth_deg": (0, 400)}, "360"),
        ({"target_jitter": -0.1}, "target_jitter"),
        ({"fovy": 180}, "fovy"),
        ({"target": (0.0, 1.0)}, "target"),
    ],
)
def test_camera_range_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CameraRanges(**kwargs)


def test_sampling_ranges_and_bad_arguments(demos, cache):
    ranges = CameraRanges(
        azimuth_deg=(0, 360),
        azimuth_relative=False,
        elevation_deg=(20, 30),
        distance_scale=(1.0, 2.0),
        target_jitter=0.0,
    )
    target = np.array([0.1, 0.5, 0.2])
    poses = sample_camera_poses(ranges, 64, np.random.default_rng(0), target, 0.0, 1.0)
    off = poses[:, :3, 3] - target
    dist = np.linalg.norm(off, axis=1)
    elev = np.degrees(np.arcsin(off[:, 2] / dist))
    assert (
        dist.min() >= 1.0 - 1e-5
        and dist.max() <= 2.0 + 1e-5
        and elev.min() >= 20 - 1e-3
        and elev.max() <= 30 + 1e-3
    )
    az = np.degrees(np.arctan2(off[:, 1], off[:, 0])) % 360
    assert az.max() - az.min() > 270  # all around
    assert default_camera_ranges("adroit/pen").target is not None
    with pytest.raises(KeyError):
        default_camera_ranges("nope/task")
    with pytest.raises(ValueError, match="num_states"):
        build_multiview_dataset(TASK, demos=demos, cache_dir=cache, num_states=10_000, progress=False)
    with pytest.raises(ValueError, match="views_per_state"):
        build_multiview_dataset(TASK, demos=demos, cache_dir=cache, views_per_state=0, progress=False)
