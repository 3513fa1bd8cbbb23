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
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["restore_policy"]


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
