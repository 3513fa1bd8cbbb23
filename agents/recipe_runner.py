"""The one ``main`` behind every agent's recipe: any task, the suite's presets, the registry's builder.

    run_agent_recipe("dp3", PRESETS, ["--task", "maniskill/PickCube-v1"])    # recipes/dp3.py
    run_agent_recipe("dp3", PRESETS, argv, suite="adroit")                   # recipes/dp3_adroit.py

``presets`` is ``{suite: {name: () -> config}}``: the suite (read from ``--task`` before the flags are parsed, or
pinned by a named recipe such as ``dp3_adroit.py``) picks the presets, ``--preset`` one of them (``quick`` by
default), and the flags override it. A bare ``--task`` name is qualified with the suite. ``task_presets``
(``{task: {preset name: cfg -> cfg}}``) adjusts a preset for one task before the flags apply: a budget sized on one
task's validation curves (Adroit door's quick preset trains 6000 steps, hammer's and pen's 2000). Nothing here
imports torch or a simulator before the flags are parsed, so ``--help`` stays fast.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

__all__ = ["presets_by_suite", "presets_for_task", "run_agent_recipe", "suite_preset", "task_suite",
           "train_overrides"]


def suite_preset(config_class: type, suite: str, *, data: Mapping[str, Any], **fields: Any) -> Any:
    """A preset of ``config_class`` for ``suite``: the suite's default task and demo settings
    (``envs.suite_defaults``), then ``data`` (``DataConfig`` fields) and the other ``fields`` (model, train, ...)."""
    from agents.imitation import DataConfig
    from envs.suite_defaults import suite_defaults

    defaults = suite_defaults(suite)
    data_config = DataConfig(**{"stop_after_success": defaults.stop_after_success, **data})
    return config_class(task=defaults.default_task, data=data_config, **fields)


def presets_by_suite(adroit: Mapping[str, Callable[[str], Any]], table_top: Mapping[str, Callable[[str], Any]]
                     ) -> dict[str, dict[str, Callable[[], Any]]]:
    """``{suite: {name: () -> config}}`` from presets ``suite -> config``: ``adroit`` for Adroit, ``table_top`` for
    MetaWorld, ManiSkill and dm-control (the last two start from MetaWorld's budgets, not tuned there yet)."""
    groups = {"adroit": adroit, "metaworld": table_top, "maniskill": table_top, "dmc": table_top}
    return {suite: {name: functools.partial(make, suite) for name, make in group.items()}
            for suite, group in groups.items()}


def _task_flag(argv: Sequence[str]) -> str | None:
    """The value of the last ``--task X`` / ``--task=X`` in argv (None when absent)."""
    value = None
    for i, arg in enumerate(argv):
        if arg == "--task" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith("--task="):
            value = arg.split("=", 1)[1]
    return value


def task_suite(task: str) -> str:
    """``"maniskill/PickCube-v1"`` -> ``"maniskill"``; a bare name (``"door"``) is looked up in the task registry
    (which imports the simulators), an unknown one is the registry's one-line error."""
    if "/" in task:
        return task.split("/", 1)[0]
    from envs.tasks import get_task

    return get_task(task).suite


def train_overrides(**fields: Any) -> Callable[[Any], Any]:
    """A task preset ``cfg -> cfg`` that replaces ``cfg.train``'s ``fields`` (e.g. ``steps=6000`` for one task)."""
    import dataclasses

    def adjust(cfg: Any) -> Any:
        return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **fields))

    return adjust


def presets_for_task(presets: Mapping[str, Callable[[], Any]], task: str,
                     task_presets: Mapping[str, Mapping[str, Callable[[Any], Any]]] | None
                     ) -> dict[str, Callable[[], Any]]:
    """One suite's presets with ``task``'s adjustments (``task_presets[task][name]: cfg -> cfg``) applied."""
    adjust = dict((task_presets or {}).get(task, {}))
    unknown = sorted(set(adjust) - set(presets))
    if unknown:
        raise ValueError(f"task presets {unknown} for {task} adjust presets that do not exist ({sorted(presets)})")
    return {name: (lambda make=make, fix=adjust[name]: fix(make())) if name in adjust else make
            for name, make in presets.items()}


def run_agent_recipe(agent: str, presets: Mapping[str, Mapping[str, Callable[[], Any]]],
                     argv: Sequence[str] | None = None, *, suite: str | None = None, default_suite: str = "adroit",
                     prepare: Callable[[Any], Any] | None = None,
                     task_presets: Mapping[str, Mapping[str, Callable[[Any], Any]]] | None = None) -> dict[str, Any]:
    """Parse a recipe's command line and run it (``agents.imitation.run_imitation``); returns the run's summary.

    Args:
        agent: a name in ``agents.registry`` (its config class, builder and demo keys).
        presets: ``{suite: {preset name: () -> config}}``.
        argv: the flags (None = ``sys.argv[1:]``).
        suite: pin the suite (named recipes: their presets and bare-name qualification whatever ``--task`` says);
            None = the suite of ``--task``, or ``default_suite`` without one.
        prepare: ``cfg -> cfg`` run on the resolved config before the run (e.g. DiffuView's pretrained backbone).
        task_presets: ``{task: {preset name: cfg -> cfg}}``, applied to the preset when ``--task`` (qualified with
            the suite) names that task and the presets are its own suite's.
    """
    import sys

    from agents import imitation
    from agents.registry import get_agent
    from agents.training.config import parse_config
    from agents.training.user_errors import ConfigError

    argv = list(sys.argv[1:] if argv is None else argv)
    spec = get_agent(agent)
    task = _task_flag(argv)
    if suite is None:
        suite = default_suite if task is None else task_suite(task)
    if suite not in presets:
        raise ConfigError(f"{agent} has no presets for the {suite!r} suite; suites: {sorted(presets)}")
    suite_presets = presets[suite]
    qualified = None if task is None else (task if "/" in task else f"{suite}/{task}")
    if qualified is not None and qualified.split("/", 1)[0] == suite:  # not onto another suite's pinned presets
        suite_presets = presets_for_task(suite_presets, qualified, task_presets)
    cfg = parse_config(spec.config_class, suite_presets, argv, default_preset="quick")
    cfg = imitation.resolve_run(cfg, suite=suite)
    if prepare is not None:
        cfg = prepare(cfg)
    build = functools.partial(spec.build, task=cfg.task)
    return imitation.run_imitation(cfg, build, data_keys=spec.data_keys)
