"""Rollout videos people can read: several evaluation episodes tiled in one clip, each marked with its outcome.

:func:`tile_episodes` lays out episodes ``[T_i, H, W, 3]`` uint8 (frame 0 = the reset, frame t = after step t) in a
grid of ``ceil(sqrt(k))`` columns, row-major in the order given; a shorter episode holds its last frame until the
longest one ends. Each tile gets a border (green: success, red: failure) and a label with the episode's name, its
step counter and its outcome. :func:`write_video` writes ``[T, H, W, 3]`` as MP4 with imageio's ffmpeg writer when
``imageio-ffmpeg`` is installed, else as a looping GIF. The frames themselves are recorded in the env copies by
``agents.video_frames.VideoFrames``; ``agents.evaluation.Evaluator`` puts the two together.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["FAILURE_RGB", "SUCCESS_RGB", "tile_episodes", "write_video"]

SUCCESS_RGB = (40, 200, 60)
FAILURE_RGB = (220, 40, 40)


def _check_frames(frames: np.ndarray, what: str) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"{what}: expected uint8 frames [T, H, W, 3] with T >= 1, got {frames.dtype} "
                         f"{tuple(frames.shape)}")
    return frames


def _label(tile: np.ndarray, text: str, rgb: tuple[int, int, int], border: int) -> np.ndarray:
    """``tile`` [H, W, 3] with a ``border``-pixel frame in ``rgb`` and ``text`` on a dark strip at its top left."""
    from PIL import Image, ImageDraw, ImageFont

    out = tile.copy()
    out[:border], out[-border:], out[:, :border], out[:, -border:] = rgb, rgb, rgb, rgb
    image = Image.fromarray(out)
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=max(8, tile.shape[0] // 16))
    left, top, right, bottom = draw.textbbox((border + 2, border + 1), text, font=font)
    draw.rectangle((left - 2, top - 1, right + 2, bottom + 1), fill=(0, 0, 0))
    draw.text((border + 2, border + 1), text, fill=rgb, font=font)
    return np.asarray(image)


def tile_episodes(episodes: Sequence[np.ndarray], successes: Sequence[bool], names: Sequence[str] | None = None,
                  border: int | None = None) -> np.ndarray:
    """One clip ``[max T_i, rows * H, cols * W, 3]`` uint8 of ``k`` episodes of equal frame size ``[H, W]``.

    Tile ``i`` is at row ``i // cols``, column ``i % cols`` (``cols = ceil(sqrt(k))``); empty grid cells stay black.
    Its label reads ``"<name> t=<step> success|failure"`` (``name`` defaults to ``ep <i>``) and its border is
    :data:`SUCCESS_RGB` or :data:`FAILURE_RGB`; ``border`` defaults to 1/64 of the tile height (at least 2 px).
    """
    if not episodes or len(episodes) != len(successes):
        raise ValueError(f"need one success flag per episode and at least one episode, got {len(episodes)} "
                         f"episodes and {len(successes)} flags")
    names = list(names) if names is not None else [f"ep {i}" for i in range(len(episodes))]
    episodes = [_check_frames(e, f"episode {i}") for i, e in enumerate(episodes)]
    h, w = episodes[0].shape[1:3]
    if any(e.shape[1:3] != (h, w) for e in episodes):
        raise ValueError(f"episodes differ in frame size: {sorted({e.shape[1:3] for e in episodes})}")
    border = max(2, h // 64) if border is None else int(border)
    cols = math.ceil(math.sqrt(len(episodes)))
    rows = math.ceil(len(episodes) / cols)
    length = max(len(e) for e in episodes)
    clip = np.zeros((length, rows * h, cols * w, 3), dtype=np.uint8)
    for i, (frames, success, name) in enumerate(zip(episodes, successes, names)):
        r, c = divmod(i, cols)
        rgb, outcome = (SUCCESS_RGB, "success") if success else (FAILURE_RGB, "failure")
        for t in range(length):
            step = min(t, len(frames) - 1)  # a finished episode holds its last frame
            clip[t, r * h:(r + 1) * h, c * w:(c + 1) * w] = _label(frames[step], f"{name} t={step} {outcome}",
                                                                  rgb, border)
    return clip


def _ffmpeg_available() -> bool:
    try:
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return False
    return True


def write_video(frames: np.ndarray, path: str | Path, fps: int = 20) -> Path:
    """Write uint8 ``[T, H, W, 3]`` to ``path`` with suffix ``.mp4`` (H.264 via imageio's ffmpeg writer; odd sizes
    padded by one black row/column) or ``.gif`` when ffmpeg is not installed; returns the path written."""
    import imageio.v2 as imageio

    frames = _check_frames(frames, "write_video")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not _ffmpeg_available():
        path = path.with_suffix(".gif")
        imageio.mimwrite(path, list(frames), duration=1000.0 / fps, loop=0)
        return path
    path = path.with_suffix(".mp4")
    pad_h, pad_w = frames.shape[1] % 2, frames.shape[2] % 2  # yuv420p needs even sizes
    if pad_h or pad_w:
        frames = np.pad(frames, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)))
    with imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                            macro_block_size=1, quality=8) as writer:
        for frame in frames:
            writer.append_data(frame)
    return path
