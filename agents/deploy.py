"""A trained policy for a control loop: ``load_policy(run_dir).act(obs) -> action``, numpy in, numpy out.

    policy = load_policy("runs/dp3/adroit_hammer/seed0")       # EMA weights, CPU
    policy.reset()                                              # at every episode start
    while running:
        action = policy.act({"agent_pos": q, "depth": d, "intrinsics": K, "extrinsics": T_cam_to_world})

What the evaluator's ``Collector`` does for a policy, done here for one robot, one step at a time:

* the observation history (``To`` frames) and the action queue (a chunk of ``Ta`` actions planned every ``Ta``
  steps) through the same :class:`~agents.receding_horizon.RecedingHorizonPolicy` the evaluation runs, whose
  state is carried from call to call in a TensorDict as the collector carries it;
* the normalisers are buffers of the restored policy, so raw observations go in and raw actions come out;
* a policy that reads ``point_cloud`` also accepts raw camera data instead: ``depth`` ``[(V,) H, W]`` in metres,
  ``intrinsics`` ``[(V,) 3, 3]``, OpenCV camera-to-world ``extrinsics`` ``[(V,) 4, 4]`` and, for an rgb cloud,
  ``pixels`` ``[(V,) H, W, 3]`` uint8; the cloud is made by the run's own env's processing (workspace crop box,
  FPS to the trained point count), so it is the cloud training saw;
* ``episode_progress`` (the episode clock input), when the policy reads it and ``obs`` lacks it, is the number of
  ``act`` calls since ``reset`` over the task's episode length, as the env computes it.

Our own rather than TorchRL's: TorchRL runs policies inside its collectors over envs; a robot loop has no env,
only observations arriving at a rate, so this adapter feeds them to the same modules.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from agents.receding_horizon import RecedingHorizonPolicy
from envs.env_layers import env_layers

__all__ = ["DeployedPolicy", "load_policy"]

CAMERA_KEYS = ("depth", "intrinsics", "extrinsics")
"""raw camera entries that stand in for ``point_cloud`` (plus ``pixels`` for an rgb cloud)."""


def _find_attr(env: Any, name: str) -> Any:
    """``name`` on ``env`` or on any env it wraps (``TransformedEnv.base_env`` chain); None when absent."""
    for layer in env_layers(env):
        value = getattr(layer, name, None)
        if value is not None:
            return value
    return None


class DeployedPolicy:
    """``reset()`` at each episode start, then ``act(obs)`` once per control step (see the module docstring).

    Args:
        policy: a restored ``DiffusionPolicy`` (eval mode; its device is used).
        observation_shapes: per-key shape of one observation, e.g. ``{"agent_pos": (24,), "point_cloud": (512, 3)}``.
        point_cloud_fn: ``(depth, intrinsics, extrinsics, pixels|None) -> [N, C]``, the run's cloud processing.
        max_episode_steps: episode length of the task (for the ``episode_progress`` clock).
        seed: seed of the sampling noise (the same seed and observations give the same actions).
        point_cloud_rgb: the cloud carries rgb (``act`` then needs ``pixels`` with the camera data); default:
            ``point_cloud_fn.rgb``.
        config, env_factory: the run's config and its env factory (``load_policy`` sets them), for loops that
            want the env the policy was evaluated on (``recipes/serve_policy.py``).
    """

    def __init__(self, policy: torch.nn.Module, observation_shapes: Mapping[str, tuple[int, ...]],
                 point_cloud_fn: Any = None, max_episode_steps: int | None = None, seed: int | None = 0,
                 point_cloud_rgb: bool | None = None, config: Any = None, env_factory: Any = None) -> None:
        self.policy = policy
        self.device = next(policy.parameters()).device
        self.obs_keys = list(policy.obs_encoder.obs_keys)
        self.observation_shapes = {k: tuple(observation_shapes[k]) for k in self.obs_keys}
        self.point_cloud_fn = point_cloud_fn
        if point_cloud_rgb is None:  # FusedPointCloud says whether its cloud carries rgb
            point_cloud_rgb = bool(getattr(point_cloud_fn, "rgb", False))
        self.point_cloud_rgb = point_cloud_rgb
        self.max_episode_steps = max_episode_steps
        self.config, self.env_factory = config, env_factory
        self.generator = None
        if seed is not None:
            self.generator = torch.Generator(device=self.device).manual_seed(int(seed))
        self.runner = RecedingHorizonPolicy.from_policy(policy, generator=self.generator)
        self.n_obs_steps, self.n_action_steps = policy.n_obs_steps, policy.n_action_steps
        self.reset()

    def reset(self) -> None:
        """Start a new episode: forget the observation history and the queued actions, restart the clock."""
        self._state: TensorDict | None = None
        self._steps = 0

    def _observation(self, obs: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """The policy's inputs ``{key: [1, ...]}`` from ``obs``, with ``point_cloud``/``episode_progress`` made."""
        out = {}
        for key in self.obs_keys:
            if key in obs:
                value = torch.as_tensor(np.asarray(obs[key]), dtype=torch.float32)
            elif key == "point_cloud" and self.point_cloud_fn is not None and all(k in obs for k in CAMERA_KEYS):
                value = self._cloud(obs)
            elif key == "episode_progress" and self.max_episode_steps:
                value = torch.tensor([self._steps / self.max_episode_steps], dtype=torch.float32)
            else:
                extra = " (or depth, intrinsics, extrinsics to build it)" if key == "point_cloud" else ""
                raise KeyError(f"observation {key!r}{extra} is missing; the policy reads {self.obs_keys}, "
                               f"got {sorted(obs)}")
            expected = self.observation_shapes[key]
            if tuple(value.shape) != expected:
                raise ValueError(f"observation {key!r} has shape {tuple(value.shape)}; the policy was trained on "
                                 f"{expected}")
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"observation {key!r} holds NaN or Inf")
            out[key] = value.unsqueeze(0).to(self.device)
        return out

    def _cloud(self, obs: Mapping[str, Any]) -> torch.Tensor:
        depth, k, pose = (torch.as_tensor(np.asarray(obs[n]), dtype=torch.float32) for n in CAMERA_KEYS)
        pixels = None
        if self.point_cloud_rgb:
            if "pixels" not in obs:
                raise KeyError("observation 'pixels' is missing: this policy's point cloud carries rgb")
            pixels = torch.as_tensor(np.asarray(obs["pixels"]))
        return self.point_cloud_fn(depth, k, pose, pixels)

    @torch.no_grad()
    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """One control step: ``obs`` (numpy arrays or tensors, unbatched) -> action ``[A]`` float32 numpy."""
        inputs = self._observation(obs)
        first = self._state is None
        td = TensorDict(inputs, batch_size=[1], device=self.device) if first else self._state
        if not first:
            td.update(inputs)
        td.set("is_init", torch.full((1, 1), first, dtype=torch.bool, device=self.device))
        td = self.runner(td)
        self._state = td
        self._steps += 1
        return td.get("action")[0].detach().to("cpu", torch.float32).numpy()


def load_policy(run_dir_or_checkpoint: str | Path, device: str | torch.device = "cpu", which: str = "ema",
                seed: int | None = 0) -> DeployedPolicy:
    """Restore a run's policy (``agents.restore.restore_policy``) as a :class:`DeployedPolicy`.

    ``run_dir_or_checkpoint``: a run dir, or one of its ``checkpoints/step_*`` folders (then that checkpoint's
    weights are loaded instead of the newest). ``which``: ``"ema"`` (what the evaluation runs) or ``"model"``.
    """
    from agents.restore import restore_policy

    path = Path(run_dir_or_checkpoint)
    checkpoint = None
    if path.parent.name == "checkpoints":
        path, checkpoint = path.parent.parent, path
    policy, cfg, env_factory = restore_policy(path, which=which, device=device)
    if checkpoint is not None:
        from agents.training.checkpoint import load_weights

        load_weights(checkpoint, policy, which=which, agent=cfg.agent)
    env = env_factory()
    try:
        spec = env.observation_spec
        shapes = {k: tuple(spec[k].shape) for k in policy.obs_encoder.obs_keys}
        cloud = _find_attr(env, "point_cloud")
        max_steps = _find_attr(env, "max_episode_steps")
    finally:
        env.close()
    return DeployedPolicy(policy, shapes, point_cloud_fn=cloud, max_episode_steps=max_steps, seed=seed,
                          config=cfg, env_factory=env_factory)
