"""Rebuild a trained policy from its run dir: ``restore_policy(run_dir) -> (policy, cfg, env_factory)``.

A run dir written by ``agents.imitation.run_imitation`` holds ``config.json`` (with ``_config_class``, e.g.
``recipes.dp3_metaworld.DP3MetaWorldConfig``) and ``checkpoints/step_*``. Restoring:

1. import the recipe module that defines the config class (a run started as ``python recipes/x.py`` records
   ``__main__.<Class>``; the class is then looked up in ``recipes/*.py`` by name);
2. ``load_config`` (validated) and the per-step observation shapes / action size from one env of the run's task
   (built with every observation key, never reset) - no demonstrations are needed;
3. build the agent with the recipe's ``restore_agent(cfg, shapes, action_dim)`` when it has one (e.g. DiffuView:
   skips the pretrained file and the text model, both inside the checkpoint), else ``build_agent(cfg.model,
   shapes, action_dim)``;
4. ``load_weights(run_dir, policy, which)`` (EMA by default; normaliser statistics are buffers, so they load too).

``env_factory`` is a picklable ``functools.partial(make_env, task, ...)`` with the run's image size, points,
cameras and the policy's observation keys: exactly what the run evaluated on.
"""

from __future__ import annotations

import functools
import importlib
import json
import re
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["find_config_class", "restore_policy"]

_ROOT = Path(__file__).resolve().parents[1]


def _import_recipe(name: str):
    if str(_ROOT) not in sys.path:
        sys.path.insert(0, str(_ROOT))
    return importlib.import_module(name)


def find_config_class(config_class: str) -> tuple[Any, type]:
    """``"module.Class"`` (from ``config.json``'s ``_config_class``) -> ``(recipe module, config class)``."""
    module_name, _, cls_name = config_class.rpartition(".")
    if not module_name or not cls_name:
        raise ValueError(f"_config_class must look like 'module.Class', got {config_class!r}")
    if module_name != "__main__":
        try:
            module = _import_recipe(module_name)
            return module, getattr(module, cls_name)
        except (ImportError, AttributeError):
            pass  # moved or run as a script: search the recipes below
    pattern = re.compile(rf"^class {re.escape(cls_name)}\(", re.MULTILINE)
    candidates = sorted(p for p in (_ROOT / "recipes").glob("*.py") if pattern.search(p.read_text()))
    if not candidates:
        raise KeyError(f"config class {cls_name!r} ({config_class}) is not defined in any of {_ROOT / 'recipes'}/*.py")
    if len(candidates) > 1:
        raise KeyError(f"config class {cls_name!r} is defined in several recipes: {[p.name for p in candidates]}")
    module = _import_recipe(f"recipes.{candidates[0].stem}")
    return module, getattr(module, cls_name)


def _env_kwargs(cfg, observations) -> dict[str, Any]:
    from agents.imitation import env_kwargs as imitation_env_kwargs

    if hasattr(cfg, "data"):
        return imitation_env_kwargs(cfg, observations)
    return {"observations": tuple(observations)}


def _shapes(cfg) -> tuple[dict[str, tuple[int, ...]], int]:
    from envs import make_env
    from envs.factory import ALL_OBSERVATIONS

    env = make_env(cfg.task, **_env_kwargs(cfg, ALL_OBSERVATIONS))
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
    from agents.training.checkpoint import load_weights
    from agents.training.config import load_config
    from envs import make_env

    run_dir = Path(run_dir)
    config_file = run_dir / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"no config.json in {run_dir} (is it a run dir written by a recipe?)")
    config_class = json.loads(config_file.read_text()).get("_config_class")
    if not config_class:
        raise KeyError(f"{config_file} has no '_config_class' entry")
    module, cls = find_config_class(config_class)
    cfg = load_config(cls, run_dir)
    shapes, action_dim = _shapes(cfg)
    if hasattr(module, "restore_agent"):
        parts = module.restore_agent(cfg, shapes, action_dim)
    elif hasattr(module, "build_agent"):
        parts = module.build_agent(cfg.model, shapes, action_dim)
    else:
        raise AttributeError(f"recipe {module.__name__} has neither restore_agent nor build_agent")
    policy = parts.policy if hasattr(parts, "policy") else parts[0]
    load_weights(run_dir, policy, which=which, agent=cfg.agent)
    policy = policy.to(device).eval()
    env_factory = functools.partial(make_env, cfg.task, **_env_kwargs(cfg, policy.obs_encoder.obs_keys))
    return policy, cfg, env_factory
