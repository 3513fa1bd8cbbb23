"""Agent registry: agent name -> :class:`AgentSpec` (the run's config class, its builder and its demo keys).

The name is the ``agent`` field every run's ``config.json`` holds, so a saved run is rebuilt from it alone
(``agents.restore``) and a recipe needs only the name (``recipes/dp3.py``). Each agent module declares its spec as
``AGENT``; the table below names the module, imported on first use, so reading a config class (a recipe's
``--help``) imports no torch.

    spec = get_agent("dp3")
    cfg = load_config(spec.config_class, run_dir)
    parts = spec.build(cfg.model, shapes, action_dim, task=cfg.task)      # -> AgentParts

Adding an agent: one module with its configs, ``build_agent`` and ``AGENT``, one line here, one recipe.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["AgentSpec", "agent_names", "get_agent"]

_AGENT_MODULES = {
    "dp": "agents.dp",
    "dp3": "agents.dp3",
    "dp4": "agents.dp4",
    "diffuview": "agents.diffuview",
}


@dataclass(frozen=True)
class AgentSpec:
    """What rl4d needs to train or restore one agent.

    Attributes:
        name: the ``agent`` field of its run configs.
        config_class: the run config (an ``agents.imitation.ImitationConfig`` with a ``model`` field).
        build: ``(model_cfg, {key: per-step shape}, action_dim, task=name) -> AgentParts`` for a new run.
        data_keys: observation keys its demos record (the policy's inputs and what its auxiliary losses read;
            needed before the agent exists, since the demos give the shapes it is built with).
        restore: the builder for a saved run, when it differs from ``build`` (DiffuView: no pretrained file or text
            model, the checkpoint holds both); None = ``build``.
    """

    name: str
    config_class: type
    build: Callable[..., Any]
    data_keys: tuple[str, ...]
    restore: Callable[..., Any] | None = None

    def restore_builder(self) -> Callable[..., Any]:
        return self.restore or self.build


def agent_names() -> list[str]:
    return sorted(_AGENT_MODULES)


def get_agent(name: str) -> AgentSpec:
    """The spec of agent ``name``; a ``KeyError`` naming the registered agents otherwise."""
    if name not in _AGENT_MODULES:
        raise KeyError(f"unknown agent {name!r}; registered agents: {agent_names()} (agents/registry.py)")
    spec = importlib.import_module(_AGENT_MODULES[name]).AGENT
    if spec.name != name:
        raise RuntimeError(f"{_AGENT_MODULES[name]}.AGENT is named {spec.name!r}, registered as {name!r}")
    return spec
