"""Rebuild a trained policy from its run dir: ``restore_policy(run_dir) -> (policy, cfg, env_factory)``.

A run dir written by ``agents.imitation.run_imitation`` holds ``config.json`` and ``checkpoints/step_*``. Restoring:

1. the ``agent`` field of ``config.json`` names the agent in ``agents.registry``, which gives the run's config
   class and builder (recipes are never imported; ``_config_class``, written by older runs as e.g.
   ``__main__.DP3MetaWorldConfig``, is not read);
2. ``load_config`` (validated) and the per-step observation shapes / action size from one env of the run's task
   (built with every observation key, never reset) - no demonstrations are needed;
3. the agent's restore builder ``(cfg.model, shapes, action_dim, task=cfg.task)`` (DiffuView's skips the
   pretrained file and the text model, both inside the checkpoint);
4. ``load_weights(run_dir, policy, which)`` (EMA by default; normaliser statistics are buffers, so they load too).

``env_factory`` is a picklable ``functools.partial(make_env, task, ...)`` with the run's image size, points,
cameras and the policy's observation keys: exactly what the run evaluated on.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["TrainingParts", "restore_policy", "restore_training"]


def _agent_spec(run_dir: str | Path):
    """The :class:`agents.registry.AgentSpec` of the agent a run dir's ``config.json`` names."""
    from agents.registry import get_agent

    config_file = Path(run_dir) / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"no config.json in {run_dir} (is it a run dir written by a recipe?)")
    agent = json.loads(config_file.read_text()).get("agent")
    if not agent:
        raise KeyError(f"{config_file} has no 'agent' entry")
    return get_agent(agent)


def _shapes(cfg) -> tuple[dict[str, tuple[int, ...]], int]:
    from agents.imitation import env_kwargs
    from envs import make_env
    from envs.factory import ALL_OBSERVATIONS

    env = make_env(cfg.task, **env_kwargs(cfg, ALL_OBSERVATIONS))
    try:
        spec = env.observation_spec
        shapes = {k: tuple(spec[k].shape) for k in ALL_OBSERVATIONS if k in spec}
        action_dim = int(env.action_spec.shape[-1])
    finally:
        env.close()
    return shapes, action_dim


def restore_policy(run_dir: str | Path, which: str = "ema", device: str | torch.device = "cpu"
                   ) -> tuple[nn.Module, Any, functools.partial]:
    """``(policy in eval mode on device, the run's config, env_factory)`` for a finished (or checkpointed) run."""
    from agents.imitation import env_kwargs
    from agents.training.checkpoint import load_weights
    from agents.training.config import load_config
    from envs import make_env

    run_dir = Path(run_dir)
    spec = _agent_spec(run_dir)
    cfg = load_config(spec.config_class, run_dir)
    shapes, action_dim = _shapes(cfg)
    policy = spec.restore_builder()(cfg.model, shapes, action_dim, task=cfg.task).policy
    load_weights(run_dir, policy, which=which, agent=cfg.agent)
    policy = policy.to(device).eval()
    env_factory = functools.partial(make_env, cfg.task, **env_kwargs(cfg, policy.obs_encoder.obs_keys))
    return policy, cfg, env_factory


@dataclass
class TrainingParts:
    """What a run trained with, rebuilt from its run dir: the agent's parts (``policy``, ``loss`` with its auxiliary
    modules, sampler keys), the validated config, the demonstrations, the checkpoint the weights came from and the
    observation keys the demos were collected with (the agent's plus its clock keys)."""

    parts: Any
    cfg: Any
    demos: Any
    checkpoint: Path
    data_keys: tuple[str, ...] = ()


def window_sampler(parts: Any, demos: Any, batch_size: int, seed: int, next_obs: bool = True):
    """A ``WindowSampler`` over ``demos`` cut the way the agent ``parts`` trained (its history, horizon, action
    steps and observation keys; ``next_obs`` adds the next-frame keys an auxiliary loss reads, if any): what the
    diagnostics of a restored run (``scripts/``, ``benchmarks/``) draw their windows from."""
    from envs.window_sampler import WindowSampler

    policy = parts.policy
    next_keys = list(parts.next_obs_keys or []) if next_obs else []
    return WindowSampler(demos, n_obs_steps=policy.n_obs_steps, horizon=policy.horizon, keys=list(parts.sampler_keys),
                         next_obs=next_keys or False, batch_size=batch_size, seed=seed,
                         n_action_steps=policy.n_action_steps)


def restore_training(run_dir: str | Path, initial: bool = False) -> TrainingParts:
    """The run's policy *and* loss modules (a world model's heads too) with the raw (not EMA) weights of its newest
    checkpoint, and its demonstrations (from the demo cache, collected again if missing): for diagnostics of
    training itself, e.g. ``scripts/loss_gradient_share.py``. ``initial=True``: the same agent as it was before its
    first step instead (seeded with ``train.seed``, normalisers fitted on the demos)."""
    from agents.imitation import with_default_action_noise
    from agents.run_demos import run_demos
    from agents.training.checkpoint import CheckpointManager, saved_state
    from agents.training.config import load_config
    from encoders.clock import clock_keys

    run_dir = Path(run_dir)
    spec = _agent_spec(run_dir)
    cfg = with_default_action_noise(load_config(spec.config_class, run_dir))
    checkpoint = CheckpointManager(run_dir / "checkpoints", cfg.agent).latest()
    if checkpoint is None:
        raise FileNotFoundError(f"no checkpoint in {run_dir}/checkpoints")
    data_keys = tuple(dict.fromkeys([*spec.data_keys, *clock_keys(cfg.model)]))
    demos = run_demos(run_dir, cfg, data_keys)  # the demos it trained on (its demos.json), not today's
    shapes = {k: tuple(demos.data[k].shape[1:]) for k in data_keys}
    torch.manual_seed(cfg.train.seed)
    parts = spec.restore_builder()(cfg.model, shapes, int(demos.data["action"].shape[-1]), task=cfg.task)
    if initial:
        parts.policy.fit_normalizers(demos.data)
    else:
        parts.policy.load_state_dict(saved_state(checkpoint, "model."), strict=True)
        parts.loss.load_state_dict(saved_state(checkpoint, "loss."), strict=True)  # holds the policy's modules too
    return TrainingParts(parts, cfg, demos, checkpoint, data_keys)
