"""Adroit experts (privileged state), registered with ``envs.experts.register_expert`` on import.

| task | expert | how |
|---|---|---|
| ``adroit/relocate`` | :class:`RelocateExpert` | IK grasp over 8 arm joints, lift, carry with the measured grip offset |
| ``adroit/hammer`` | :class:`HammerExpert` | fixed joint-space grasp (stiff fingers), lift, IK-aimed strike |
| ``adroit/door`` | :class:`DoorExpert` | IK hook grasp, latch turn, pull, round the free edge, push from behind |
| ``adroit/pen`` | :class:`PenMpcExpert` in a :class:`Rehearsal` | sampling MPC (spline plans, ``mujoco.rollout`` on a model copy); up to 3 private rehearsals of the episode, the first that succeeds is played back |

Factories take ``(task_name, env)`` with ``env`` from ``envs.make_env`` and read the model from its simulator
handle. ``pen_expert_factory(rehearsals=3, **planner)`` makes a pen factory with a custom planner budget (tests use
it; ``rehearsals=0`` gives the bare planner).
"""

from __future__ import annotations

import functools
from typing import Any

from envs.experts.adroit.door import DoorExpert
from envs.experts.adroit.hammer import HammerExpert
from envs.experts.adroit.pen import PenMpcExpert
from envs.experts.adroit.relocate import RelocateExpert
from envs.experts.base import Controller, get_sim, register_expert
from envs.experts.rehearsal import Rehearsal

__all__ = [
    "DEMO_ACTION_NOISE",
    "EXPERT_VERSION",
    "DoorExpert",
    "HammerExpert",
    "PenMpcExpert",
    "Rehearsal",
    "RelocateExpert",
    "pen_expert_factory",
]

#: Part of the demo cache key (``envs.demos``), per task: bump a task's entry when its controller changes what it does.
EXPERT_VERSION = {"adroit/door": "adroit-2", "adroit/hammer": "adroit-2", "adroit/relocate": "adroit-2",
                  "adroit/pen": "adroit-pen-4"}
#: DART execution-noise std of each task's demos by default (``envs.demos.default_action_noise``; recipes use it when
#: ``--data.action_noise`` is not given). Measured: the hammer expert succeeds in 87 % of episodes at std 0.05 (100 % at
#: 0) and DP3 trained on its std-0.05 demos beat clean demos (28 % vs 5 % on 60 validation episodes); door 8/8 at 0.05.
#: The pen's rehearsal plays a rehearsed plan back, which noise breaks, so the pen has none.
DEMO_ACTION_NOISE = {"adroit/hammer": 0.05, "adroit/door": 0.05}
# pen-2: 48 x 2 plans per step (was 24 x 1) and holds the pen once it has been at the goal (hold_after);
# pen-3: rehearses each episode up to 3 times and plays back the first that succeeds (envs/experts/rehearsal.py).
# adroit-2 / pen-4: a single-process collection's first episode no longer starts one expert step (and one DART draw)
# ahead: TorchRL's Collector probed the stateful expert once before the rollout (fixed by ExpertPolicy.spec, 2b5243d).


def _relocate(task_name: str, env: Any) -> Controller:
    return RelocateExpert(get_sim(env).model)


def _hammer(task_name: str, env: Any) -> Controller:
    return HammerExpert(get_sim(env).model)


def _door(task_name: str, env: Any) -> Controller:
    return DoorExpert(get_sim(env).model)


def _pen(task_name: str, env: Any, rehearsals: int = 3, **planner: Any) -> Controller:
    planner_ = PenMpcExpert(get_sim(env).model, **planner)
    if rehearsals == 0:
        return planner_
    steps = int(getattr(env, "max_episode_steps", None) or env.task.max_episode_steps)
    return Rehearsal(planner_, episode_steps=steps, attempts=rehearsals)


def pen_expert_factory(rehearsals: int = 3, **planner: Any):
    """A pen factory ``(task_name, env) -> Controller`` with ``rehearsals`` (0 = the bare :class:`PenMpcExpert`)
    and planner settings (``samples=``, ``horizon=``, ...)."""
    return functools.partial(_pen, rehearsals=rehearsals, **planner)


register_expert("adroit/relocate", _relocate)
register_expert("adroit/pen", _pen)
register_expert("adroit/hammer", _hammer)
register_expert("adroit/door", _door)
