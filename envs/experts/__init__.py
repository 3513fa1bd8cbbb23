"""Scripted experts that read privileged simulator state (see ``docs/CONVENTIONS.md``, "Experts").

``make_expert(task_name, env)`` builds a TorchRL policy for an env from ``envs.make_env``. The per-family expert
modules (``metaworld``, ``adroit``, ``maniskill``, ``dmc``, ``dmc_learned``: SAC-trained, cached) register their
factories when imported; they are imported lazily, on the first ``make_expert``/``registered_experts`` call, so
importing ``envs.experts`` stays cheap.
"""

from __future__ import annotations

import importlib

from envs.experts.base import (
    Controller,
    ControllerFactory,
    ExpertPolicy,
    episode_controller_seed,
    get_sim,
    make_expert,
    register_expert,
    registered_experts,
)

__all__ = [
    "Controller",
    "ControllerFactory",
    "ExpertPolicy",
    "episode_controller_seed",
    "get_sim",
    "make_expert",
    "register_expert",
    "registered_experts",
]

# Modules that register the built-in experts (imported on the first ``make_expert``/``registered_experts`` call).
_BUILTIN_EXPERT_MODULES = (
    "envs.experts.metaworld", "envs.experts.adroit", "envs.experts.maniskill", "envs.experts.dmc",
    "envs.experts.dmc_learned",
)
_loaded = False


def _load_builtin_experts() -> None:
    global _loaded
    if _loaded:
        return
    for name in _BUILTIN_EXPERT_MODULES:
        importlib.import_module(name)
    _loaded = True
