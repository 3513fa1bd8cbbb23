"""LeRobot datasets in and out of rl4d's demo storage: parquet frames + episode index, images and videos decoded.

Read (``import_lerobot``): a local LeRobot dataset folder, codebase v2.x (``data/chunk-*/episode_*.parquet``, one
mp4 per episode and video key) or v3.0 (``data/chunk-*/file-*.parquet`` holding many episodes, videos concatenated
per file and located by ``meta/episodes``' timestamps). Frames are ordered by ``(episode_index, frame_index)``;
``dtype: image`` features (PNG/JPEG bytes inside the parquet) are decoded with Pillow, ``dtype: video`` features with
PyAV (FFmpeg), numeric features come out with the shape ``meta/info.json`` gives them.

Write (``export_lerobot``): codebase v2.1, which LeRobot loads and converts to v3.0 with its own converter: one
parquet per episode, images stored losslessly as PNG inside the parquet (``dtype: image``, so rl4d -> LeRobot -> rl4d
is exact), ``meta/info.json``, ``episodes.jsonl``, ``tasks.jsonl`` (the task's instruction) and
``episodes_stats.jsonl``. rl4d's extra keys (point clouds, metric depth, camera matrices) are written as float32
features under ``observation.*`` names; LeRobot carries them as ordinary array features.

Key names map LeRobot -> rl4d (:data:`LEROBOT_KEYS`; a dataset with one ``observation.images.<camera>`` and no
``observation.image`` maps that camera to ``pixels``). The episode layout, caching and checks are those of every
importer (``envs.imported_demos``).
"""
from __future__ import annotations

import io
import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from envs.imported_demos import check_episode_ends, check_required, source_fingerprint, write_imported_demos

__all__ = ["LEROBOT_KEYS", "export_lerobot", "import_lerobot"]

LEROBOT_KEYS: dict[str, str] = {
    "observation.state": "agent_pos", "action": "action", "observation.image": "pixels",
    "observation.point_cloud": "point_cloud", "observation.depth": "depth",
    "observation.intrinsics": "intrinsics", "observation.extrinsics": "extrinsics",
}
"""LeRobot feature -> rl4d key."""


def _info(path: Path) -> dict:
    if not path.is_dir():
        raise FileNotFoundError(f"LeRobot dataset {path} does not exist (expected a folder with meta/info.json)")
    info_path = path / "meta" / "info.json"
    if not info_path.exists():
        raise FileNotFoundError(f"{path} has no meta/info.json: not a LeRobot dataset folder")
    try:
        info = json.loads(info_path.read_text())
    except ValueError as err:
        raise ValueError(f"{info_path} is not valid JSON ({err})") from err
    version = str(info.get("codebase_version", ""))
    if not version.startswith(("v2", "v3")):
        raise ValueError(f"{path}: LeRobot codebase_version {version!r} is not supported (v2.x and v3.0 are)")
    if "features" not in info:
        raise KeyError(f"{info_path} has no 'features'")
    return info


def _default_keys(features: Mapping[str, dict]) -> dict[str, str]:
    keys = dict(LEROBOT_KEYS)
    cameras = [k for k, f in features.items() if k.startswith("observation.images.") and
               f.get("dtype") in ("image", "video")]
    if "observation.image" not in features and len(cameras) == 1:
        keys[cameras[0]] = "pixels"
    return keys


def _numeric(column, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A parquet column of (nested) lists or scalars -> ``[n, *shape]``."""
    import pyarrow as pa

    flat = column.combine_chunks() if hasattr(column, "combine_chunks") else column
    while pa.types.is_list(flat.type) or pa.types.is_large_list(flat.type) or pa.types.is_fixed_size_list(flat.type):
        flat = flat.flatten()
    values = flat.to_numpy(zero_copy_only=False)
    n = len(column)
    try:
        return values.reshape(n, *shape)
    except ValueError as err:
        raise ValueError(f"feature {name!r}: {values.size} values for {n} frames do not fit its shape {list(shape)}"
                         ) from err


def _decode_images(column, name: str) -> np.ndarray:
    from PIL import Image

    frames = []
    for item in column.to_pylist():
        data = item.get("bytes") if isinstance(item, dict) else item
        if data is None:
            raise ValueError(f"feature {name!r}: an image frame has no bytes (images stored as external files "
                             "are not supported)")
        frames.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
    return np.stack(frames)


def _decode_video(file: Path, first: int, count: int, name: str) -> np.ndarray:
    """Frames ``[first, first + count)`` of ``file`` as uint8 ``[count, H, W, 3]`` (PyAV)."""
    import av

    if not file.exists():
        raise FileNotFoundError(f"video of feature {name!r} is missing: {file}")
    frames = []
    with av.open(str(file)) as container:
        for i, frame in enumerate(container.decode(video=0)):
            if i >= first + count:
                break
            if i >= first:
                frames.append(frame.to_ndarray(format="rgb24"))
    if len(frames) != count:
        raise ValueError(f"{file} holds {first + len(frames)} frames, feature {name!r} needs {first + count}")
    return np.stack(frames)


def _video_frames(path: Path, info: dict, key: str, episodes: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """All frames of video feature ``key``, episode after episode (v2: a file per episode; v3: per meta/episodes)."""
    template = info.get("video_path")
    if not template:
        raise KeyError(f"{path}/meta/info.json has a video feature {key!r} but no video_path")
    chunk_size = int(info.get("chunks_size", 1000))
    if str(info["codebase_version"]).startswith("v2"):
        parts = [_decode_video(path / template.format(episode_chunk=int(e) // chunk_size, video_key=key,
                                                      episode_index=int(e)), 0, int(n), key)
                 for e, n in zip(episodes, counts)]
        return np.concatenate(parts)
    import pyarrow.parquet as pq

    meta = pq.read_table(sorted((path / "meta" / "episodes").rglob("*.parquet"))).to_pylist()
    by_episode = {int(m["episode_index"]): m for m in meta}
    fps = float(info["fps"])
    parts = []
    for e, n in zip(episodes, counts):
        m = by_episode[int(e)]
        file = path / template.format(video_key=key, chunk_index=int(m[f"videos/{key}/chunk_index"]),
                                      file_index=int(m[f"videos/{key}/file_index"]))
        parts.append(_decode_video(file, round(float(m[f"videos/{key}/from_timestamp"]) * fps), int(n), key))
    return np.concatenate(parts)


def import_lerobot(path: str | os.PathLike, task: str, keys: Mapping[str, str] | None = None,
                   required: tuple[str, ...] = (), max_episode_steps: int | None = None,
                   cache_dir: str | os.PathLike | None = None):
    """A local LeRobot dataset (v2.x or v3.0) as a :class:`envs.demos.DemoDataset` (imported once, then cached).

    Arguments as :func:`envs.zarr_demos.import_zarr`; ``keys`` maps LeRobot feature -> rl4d key (default
    :data:`LEROBOT_KEYS`).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path).expanduser().resolve()
    info = _info(path)
    features = info["features"]
    keys = dict(_default_keys(features) if keys is None else keys)
    present = {f: r for f, r in keys.items() if f in features}
    if "action" not in present.values():
        raise KeyError(f"{path}: no feature maps to 'action' (map: {keys}; features: {sorted(features)})")
    check_required(tuple(required), set(present.values()), path, list(features),
                   lambda key: [f for f, r in keys.items() if r == key] or [key], max_episode_steps)
    files = sorted((path / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"{path}/data holds no parquet files")
    table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
    for column in ("episode_index", "frame_index"):
        if column not in table.column_names:
            raise KeyError(f"{path}: the parquet frames have no {column!r} column")
    order = np.lexsort((table["frame_index"].to_numpy(), table["episode_index"].to_numpy()))
    table = table.take(pa.array(order))
    episode_index = table["episode_index"].to_numpy()
    frame_index = table["frame_index"].to_numpy()
    boundaries = np.flatnonzero(np.diff(episode_index)) + 1
    ends = np.concatenate([boundaries, [len(episode_index)]])
    starts = np.concatenate([[0], boundaries])
    if not all((frame_index[s:e] == np.arange(e - s)).all() for s, e in zip(starts, ends)):
        raise ValueError(f"{path}: frame_index does not count 0, 1, ... within every episode (missing frames?)")
    ends = check_episode_ends(ends, len(episode_index), path)
    episodes, counts = episode_index[starts], ends - starts
    columns = {}
    for feature, rl4d_key in present.items():
        spec = features[feature]
        if spec.get("dtype") == "video":
            array = _video_frames(path, info, feature, episodes, counts)
        elif feature not in table.column_names:
            raise KeyError(f"{path}: feature {feature!r} is declared in meta/info.json but not in the parquet frames")
        elif spec.get("dtype") == "image":
            array = _decode_images(table[feature], feature)
        else:
            array = _numeric(table[feature], tuple(int(s) for s in spec.get("shape", [1])), feature)
        columns[rl4d_key] = torch.from_numpy(np.array(array))  # a writable copy (parquet buffers are read-only)
    config = {"source": "lerobot", "path": str(path), "files": source_fingerprint(path), "keys": present}
    return write_imported_demos(columns, ends, task, config, path, cache_dir=cache_dir,
                                max_episode_steps=max_episode_steps)


def _png(frame: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(frame).save(out, format="PNG")
    return out.getvalue()


def _stats(value: np.ndarray, image: bool) -> dict:
    """LeRobot's per-episode feature statistics (images: per channel in [0, 1], shape [3, 1, 1])."""
    if image:
        x = value.astype(np.float64).reshape(-1, 3) / 255.0
        shape = (3, 1, 1)
    else:
        x = value.astype(np.float64).reshape(value.shape[0], -1)
        shape = value.shape[1:]
    stats = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    out = {k: v.reshape(shape).tolist() for k, v in stats.items()}
    out["count"] = [int(value.shape[0])]
    return out


def export_lerobot(demos, path: str | os.PathLike, keys: Mapping[str, str] | None = None, fps: int = 10,
                   instruction: str | None = None, robot_type: str | None = None) -> Path:
    """Write an rl4d :class:`~envs.demos.DemoDataset` as a LeRobot v2.1 dataset folder at ``path``.

    ``keys`` maps LeRobot feature -> rl4d key (default :data:`LEROBOT_KEYS`; columns the demos lack are skipped);
    every demo row becomes a frame (an episode of ``L`` actions -> ``L + 1`` frames, the last with rl4d's zero
    action). ``instruction`` defaults to the task's instruction from the registry.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path).expanduser()
    if path.exists():
        raise FileExistsError(f"{path} exists; export to a new path")
    keys = dict(LEROBOT_KEYS if keys is None else keys)
    if instruction is None:
        from envs.tasks import get_task

        instruction = getattr(get_task(demos.task), "instruction", None) or demos.task
    columns = {f: r for f, r in keys.items() if r in demos.data.keys()}  # noqa: SIM118 (a TensorDict)
    features: dict[str, dict] = {}
    for feature, rl4d_key in columns.items():
        value = demos.data.get(rl4d_key)
        image = rl4d_key == "pixels"
        features[feature] = {"dtype": "image" if image else str(value.dtype).removeprefix("torch."),
                             "shape": list(value.shape[1:]),
                             "names": ["height", "width", "channel"] if image else None}
    for name, dtype in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                        ("index", "int64"), ("task_index", "int64")):
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    (path / "meta").mkdir(parents=True)
    index = 0
    episodes, stats_lines = [], []
    for e in range(demos.num_episodes):
        rows = demos.episode(e)
        n = rows.shape[0]
        arrays: dict[str, pa.Array] = {}
        stats = {}
        for feature, rl4d_key in columns.items():
            value = rows.get(rl4d_key).numpy()
            if rl4d_key == "pixels":
                arrays[feature] = pa.array([{"bytes": _png(f), "path": None} for f in value],
                                           type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
            else:
                flat = pa.array(value.reshape(-1))
                for size in reversed(value.shape[1:]):
                    flat = pa.FixedSizeListArray.from_arrays(flat, size)
                arrays[feature] = flat
            stats[feature] = _stats(value, rl4d_key == "pixels")
        arrays["timestamp"] = pa.array((np.arange(n) / fps).astype(np.float32))
        arrays["frame_index"] = pa.array(np.arange(n, dtype=np.int64))
        arrays["episode_index"] = pa.array(np.full(n, e, dtype=np.int64))
        arrays["index"] = pa.array(np.arange(index, index + n, dtype=np.int64))
        arrays["task_index"] = pa.array(np.zeros(n, dtype=np.int64))
        file = path / "data" / f"chunk-{e // 1000:03d}" / f"episode_{e:06d}.parquet"
        file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(arrays), file)
        episodes.append({"episode_index": e, "tasks": [instruction], "length": n})
        stats_lines.append({"episode_index": e, "stats": stats})
        index += n
    info = {
        "codebase_version": "v2.1", "robot_type": robot_type, "total_episodes": demos.num_episodes,
        "total_frames": index, "total_tasks": 1, "total_videos": 0,
        "total_chunks": (demos.num_episodes - 1) // 1000 + 1, "chunks_size": 1000, "fps": fps,
        "splits": {"train": f"0:{demos.num_episodes}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None, "features": features,
    }
    (path / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (path / "meta" / "episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    (path / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": instruction}) + "\n")
    (path / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats_lines))
    return path
