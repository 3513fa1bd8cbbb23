"""Adroit experts (privileged state), registered with ``envs.experts.register_expert`` on import.

| task | expert | how |
|---|---|---|
| ``adroit/relocate`` | :class:`RelocateExpert` | IK grasp over 8 arm joints, lift, carry with the measured grip offset |
| ``adroit/hammer`` | :class:`HammerExpert` | fixed joint-space grasp (stiff fingers), lift, IK-aimed strike |
| ``adroit/door`` | :class:`DoorExpert` | IK hook grasp, latch turn, pull, round the free edge, push from behind |
| ``adroit/pen`` | :class:`PenMpcExpert` | sampling MPC (spline plans, ``mujoco.rollout`` on a model copy) |

Factories take ``(task_name, env)`` with ``env`` from ``envs.make_env`` and read the model from its simulator
handle. ``pen_expert_factory(**planner)`` makes a pen factory with a custom planner budget (tests use it).
"""

from __future__ import annotations

import functools
from typing import Any

from envs.experts.adroit.door import DoorExpert
from envs.experts.adroit.hammer import HammerExpert
from envs.experts.adroit.pen import PenMpcExpert
from envs.experts.adroit.relocate import RelocateExpert
from envs.experts.base import Controller, get_sim, register_expert

__all__ = ["EXPERT_VERSION", "DoorExpert", "HammerExpert", "RelocateExpert", "PenMpcExpert", "pen_expert_factory"]

#: Part of the demo cache key (``envs.demos``), per task: bump a task's entry when its controller changes what it does.
EXPERT_VERSION = {"adroit/door": "adroit-1", "adroit/hammer": "adroit-1", "adroit/relocate": "adroit-1",
                  "adroit/pen": "adroit-pen-2"}  # pen-2: holds the pen once it has been at the goal (hold_after)


def _relocate(task_name: str, env: Any) -> Controller:
    return RelocateExpert(get_sim(env).model)


def _hammer(task_name: str, env: Any) -> Controller:
    return HammerExpert(get_sim(env).model)


def _door(task_name: str, env: Any) -> Controller:
    return DoorExpert(get_sim(env).model)


def _pen(task_name: str, env: Any, **planner: Any) -> Controller:
    return PenMpcExpert(get_sim(env).model, **planner)


def pen_expert_factory(**planner: Any):
    """A ``(task_name, env) -> PenMpcExpert`` factory with planner settings (``samples=``, ``horizon=``, ...)."""
    return functools.partial(_pen, **planner)


register_expert("adroit/relocate", _relocate)
register_expert("adroit/pen", _pen)
register_expert("adroit/hammer", _hammer)
register_expert("adroit/door", _door)
