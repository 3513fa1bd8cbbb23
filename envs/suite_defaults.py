"""Defaults every agent's recipe shares per suite (Adroit, MetaWorld, ManiSkill, dm-control), in one table.

The per-task defaults live with the task: the episode length in ``envs.tasks.TaskSpec.max_episode_steps``, the
expert's DART demo noise in its expert module (``envs.demos.default_action_noise``). This module imports nothing
heavy, so a recipe reads it before its ``--help`` is answered.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SUITE_DEFAULTS", "SuiteDefaults", "suite_defaults"]


@dataclass(frozen=True)
class SuiteDefaults:
    """What a recipe assumes of a suite unless told otherwise.

    Attributes:
        default_task: the task trained without ``--task`` (bare; the recipe qualifies it with the suite).
        stop_after_success: end stored demos once success has held (``DataConfig.stop_after_success``).
            MetaWorld's scripted policies sometimes undo a success, and evaluation ends an episode at its first
            success, so frames after it are never met; Adroit's demos keep the full episode (the experts hold the
            success and the policies read the episode clock).
    """

    default_task: str
    stop_after_success: bool


SUITE_DEFAULTS = {
    "adroit": SuiteDefaults(default_task="hammer", stop_after_success=False),
    "metaworld": SuiteDefaults(default_task="button-press-v3", stop_after_success=True),
    "maniskill": SuiteDefaults(default_task="PickCube-v1", stop_after_success=True),
    "dmc": SuiteDefaults(default_task="reacher-easy", stop_after_success=True),
}


def suite_defaults(suite: str) -> SuiteDefaults:
    """The defaults of ``suite``; a ``KeyError`` naming the known suites otherwise."""
    if suite not in SUITE_DEFAULTS:
        raise KeyError(f"unknown suite {suite!r}; suites: {sorted(SUITE_DEFAULTS)}")
    return SUITE_DEFAULTS[suite]
