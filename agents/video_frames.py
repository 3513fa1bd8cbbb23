"""Frames for rollout videos, recorded inside each evaluation env copy at a viewing size the policy never sees.

``VideoFrames(size, seeds)`` is a TorchRL ``Transform`` on one env copy (it runs in the copy's own process under
``ParallelEnv``). The evaluator's per-copy seeding layer calls :meth:`VideoFrames.start_seed` with the copy's seed
before each wave; when that seed is one of ``seeds``, the next episode (reset up to its first ``done``) is recorded,
one RGB frame ``[size, size * W / H, 3]`` uint8 after the reset and after every step, and
:meth:`VideoFrames.take_frames` hands the finished clips over (``{seed: [T, h, w, 3]}``). Nothing is written into
the tensordicts, so the observations, their specs and the shared-memory buffers stay as they are.

A frame is the policy's own camera (view 0) re-rendered: on MuJoCo suites from the step's ``extrinsics`` and
``intrinsics`` (same pose and field of view; at the policy's size it is the observed ``pixels`` exactly) by a
second ``MujocoRGBDRenderer`` at the viewing size, so the observations' renderer is untouched; on envs without a MuJoCo model (ManiSkill) or without those keys, the
step's ``pixels`` upscaled with nearest neighbour. Episodes that are not recorded cost nothing.

Our own, not TorchRL's ``VideoRecorder``: it records a tensordict key (the policy-size ``pixels``) of every episode.
"""
from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

__all__ = ["VideoFrames"]


def _first_view(x: torch.Tensor, per_view_dims: int) -> np.ndarray:
    """View 0 of a per-step entry that is ``[...]`` for one camera or ``[V, ...]`` for several."""
    x = x.detach().cpu()
    return (x[0] if x.ndim > per_view_dims else x).numpy()


class VideoFrames(Transform):
    """Record the episodes started from ``seeds`` at viewing height ``size`` (see the module docstring)."""

    def __init__(self, size: int, seeds: Iterable[int]) -> None:
        super().__init__()
        if int(size) < 8:
            raise ValueError(f"video size must be >= 8 pixels, got {size}")
        self.size, self.seeds = int(size), frozenset(int(s) for s in seeds)
        self._armed_seed: int | None = None
        self._recording: int | None = None
        self._clips: dict[int, list[np.ndarray]] = {}
        self._renderer = None

    # ------------------------------------------------------------------ control (from the evaluator)
    def start_seed(self, seed: int | None) -> None:
        """The copy was seeded with ``seed``: its next episode is recorded when ``seed`` is one of ``seeds``."""
        self._recording = None
        self._armed_seed = int(seed) if seed is not None and int(seed) in self.seeds else None

    def take_frames(self) -> dict[int, np.ndarray]:
        """The clips recorded since the last call, ``{seed: uint8 [T, h, w, 3]}`` (T = steps + 1)."""
        clips = {seed: np.stack(frames) for seed, frames in self._clips.items() if frames}
        self._clips = {}
        return clips

    # ------------------------------------------------------------------ Transform hooks
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._recording, self._armed_seed = self._armed_seed, None
        if self._recording is not None:
            self._clips[self._recording] = []
            self._record(tensordict_reset)
        return tensordict_reset

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._recording is not None:
            self._record(next_tensordict)
            if bool(next_tensordict.get("done").any()):
                self._recording = None
        return next_tensordict

    def _record(self, td: TensorDictBase) -> None:
        frame = self._frame(td)
        if frame is None:  # the env gives nothing to draw from: no clip (the evaluator warns)
            self._clips.pop(self._recording, None)
            self._recording = None
        else:
            self._clips[self._recording].append(frame)

    # ------------------------------------------------------------------ rendering
    def _frame(self, td: TensorDictBase) -> np.ndarray | None:
        """The frame of ``td``'s state, or None when the env writes neither the camera keys nor ``pixels``."""
        keys = td.keys()
        model_data = self._mujoco_model_data()
        if model_data is not None and "extrinsics" in keys and "intrinsics" in keys:
            return self._render(*model_data, _first_view(td.get("extrinsics"), 2),
                                _first_view(td.get("intrinsics"), 2))
        if "pixels" in keys:
            return self._upscale(_first_view(td.get("pixels"), 3))
        return None

    def _mujoco_model_data(self):
        from envs import get_sim

        try:
            sim = get_sim(self.container)
        except ValueError:
            return None
        model, data = getattr(sim, "model", None), getattr(sim, "data", None)
        return None if model is None or data is None or not hasattr(model, "vis") else (model, data)

    def _render(self, model, data, pose: np.ndarray, k: np.ndarray) -> np.ndarray:
        from envs.mujoco_renderer import MujocoRGBDRenderer

        height = 2.0 * float(k[1, 2])  # intrinsics_from_fovy puts the principal point at the image centre
        width = 2.0 * float(k[0, 2])
        fovy = math.degrees(2.0 * math.atan(0.5 * height / float(k[1, 1])))
        size = (self.size, max(1, round(self.size * width / height)))
        if self._renderer is None or (self._renderer.height, self._renderer.width) != size:
            self._renderer = MujocoRGBDRenderer(model, *size, opaque_depth=False)
        # a named scene camera is built as that camera (MuJoCo lights a free camera's scene differently), then
        # posed exactly as observed, as the env's own renderer does
        cameras = getattr(self.container, "cameras", None) or [None]
        name = getattr(cameras[0], "name", None)
        cam_id = self._renderer.named_camera_id(name) if name is not None else None
        rgb, _ = self._renderer.render(data, cam_id=cam_id, pose=pose, fovy=fovy)
        return rgb

    def _upscale(self, pixels: np.ndarray) -> np.ndarray:
        from PIL import Image

        h, w = pixels.shape[:2]
        return np.asarray(Image.fromarray(pixels).resize((max(1, round(self.size * w / h)), self.size),
                                                         Image.NEAREST))
