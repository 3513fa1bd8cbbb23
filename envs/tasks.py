"""Task registry: every task rl4d can build, with its camera, workspace box and instruction.

Names are ``"<suite>/<task>"``: ``adroit/door``, ``adroit/hammer``, ``adroit/pen``, ``adroit/relocate``, the 50
MetaWorld v3 tasks ``metaworld/<env name>`` (e.g. ``metaworld/button-press-v3``) and the ManiSkill3 table-top tasks
``maniskill/<env id>`` (e.g. ``maniskill/PickCube-v1``; their table is ``envs/maniskill_tasks.py``).

Workspace boxes (world frame, metres) crop point clouds to the robot hand and the task objects:

* Adroit: the table top is the plane z = 0, so every box starts at z = 0.005 (drops the table). x/y keep the hand
  (palm at y ~ -0.27, forearm from y ~ -0.7, cut at y = -0.4 so only its distal part remains) and the objects:
  door 0.6 m wide door frame at y ~ 0.25; hammer + nail board around x,y in [-0.3, 0.1]; pen and its goal above
  the palm (the hand is fixed); relocate ball (x,y in +-0.15 on the table) and its goal (up to z ~ 0.35).
* MetaWorld: the table top is z = 0 with a 12 cm retaining wall at x = +-0.7, y = 0.2 and y = 1.0; the box
  x in [-0.6, 0.6], y in [0.3, 0.96], z in [0.005, 0.45] keeps the gripper, the objects and the goal markers and
  drops the table, the walls and most of the upper arm.
* ManiSkill: see ``envs/maniskill_tasks.py`` (table top z = 0, objects within ~0.25 m of the origin).
"""

from __future__ import annotations

import dataclasses
import difflib

import numpy as np


class UnknownTaskError(KeyError):
    """A task name that is not in the registry (a user error: recipes print it as one line)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class TaskUnavailableError(UnknownTaskError):
    """A task rl4d knows that cannot be built on this machine: its assets must be downloaded, or its simulator
    is missing (ManiSkill not installed, no Vulkan device). A user error like an unknown name (the recipes print
    it as one line); the message says what is missing and what to do."""


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Static description of one task.

    Attributes:
        name: ``"<suite>/<task>"``.
        suite: ``"adroit"``, ``"metaworld"`` or ``"maniskill"``.
        env_id: gymnasium id (Adroit, e.g. ``AdroitHandDoor-v1``; ManiSkill, e.g. ``PickCube-v1``) or MetaWorld env
            name (``button-press-v3``).
        default_camera: camera of the scene XML used when ``make_env(cameras=None)``.
        workspace_min, workspace_max: xyz corners of the point-cloud crop box (world frame, metres).
        instruction: a short language instruction.
        max_episode_steps: default episode length (truncation).
        action_dim: size of the action vector (all actions in [-1, 1]).
        agent_pos_dim: size of ``agent_pos``.
        agent_pos_doc: what ``agent_pos`` holds.
    """

    name: str
    suite: str
    env_id: str
    default_camera: str
    workspace_min: tuple[float, float, float]
    workspace_max: tuple[float, float, float]
    instruction: str
    max_episode_steps: int
    action_dim: int
    agent_pos_dim: int
    agent_pos_doc: str

    @property
    def workspace_center(self) -> np.ndarray:
        return (np.asarray(self.workspace_min) + np.asarray(self.workspace_max)) / 2.0

    @property
    def workspace_box(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.workspace_min, dtype=np.float32), np.asarray(self.workspace_max, dtype=np.float32)


_ADROIT_JOINTS = "qpos of the robot joints (arm slides/rotations, wrist, fingers; not the object or goal)"

_ADROIT = [
    TaskSpec(
        "adroit/door", "adroit", "AdroitHandDoor-v1", "fixed", (-0.5, -0.4, 0.005), (0.5, 0.45, 0.6),
        "open the door by turning the handle and pulling it", 200, 28, 28,
        "28 joint positions: " + _ADROIT_JOINTS,
    ),
    TaskSpec(
        "adroit/hammer", "adroit", "AdroitHandHammer-v1", "fixed", (-0.4, -0.4, 0.005), (0.4, 0.3, 0.6),
        "pick up the hammer and drive the nail into the board", 200, 26, 26,
        "26 joint positions: " + _ADROIT_JOINTS,
    ),
    TaskSpec(
        "adroit/pen", "adroit", "AdroitHandPen-v1", "fixed", (-0.35, -0.4, 0.005), (0.35, 0.15, 0.6),
        "rotate the pen in the hand to match the goal orientation", 200, 24, 24,
        "24 joint positions (wrist + fingers): " + _ADROIT_JOINTS,
    ),
    TaskSpec(
        "adroit/relocate", "adroit", "AdroitHandRelocate-v1", "fixed", (-0.5, -0.4, 0.005), (0.5, 0.5, 0.6),
        "pick up the ball and move it to the green target", 200, 30, 30,
        "30 joint positions: " + _ADROIT_JOINTS,
    ),
]

# Hand-written instructions for common MetaWorld tasks; the rest are derived from the env name.
_MW_INSTRUCTIONS = {
    "assembly-v3": "put the ring on the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "button-press-v3": "press the button",
    "button-press-topdown-v3": "press the button from the top",
    "coffee-push-v3": "push the coffee mug under the machine",
    "dial-turn-v3": "rotate the dial",
    "door-open-v3": "open the door",
    "door-close-v3": "close the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "hammer-v3": "hammer the nail into the wall",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "push-v3": "push the puck to the goal",
    "reach-v3": "reach the goal position",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "peg-insert-side-v3": "insert the peg into the side hole",
}

_MW_BOX = ((-0.6, 0.3, 0.005), (0.6, 0.96, 0.45))


def _metaworld_tasks() -> list[TaskSpec]:
    try:
        import metaworld
    except ImportError:  # pragma: no cover - metaworld is a hard dependency, keep the registry importable anyway
        return []
    tasks = []
    for env_name in sorted(metaworld.ALL_V3_ENVIRONMENTS):
        words = env_name.removesuffix("-v3").replace("-", " ")
        tasks.append(
            TaskSpec(
                f"metaworld/{env_name}", "metaworld", env_name, "corner2", _MW_BOX[0], _MW_BOX[1],
                _MW_INSTRUCTIONS.get(env_name, f"{words} task"), 200, 4, 4,
                "4: end-effector xyz + gripper opening (obs[0:4]; not the object or goal)",
            )
        )
    return tasks


def _maniskill_tasks() -> list[TaskSpec]:
    from envs.maniskill_tasks import maniskill_tasks  # a static table: no mani_skill import

    return maniskill_tasks()


def _dmc_tasks() -> list[TaskSpec]:
    """The DeepMind Control Suite tasks ``dmc/<domain>-<task>`` (table, boxes, success rules: ``envs/dmc_tasks.py``)."""
    from envs.dmc_tasks import dmc_tasks  # a static table: no dm_control import

    return dmc_tasks()


_REGISTRY: dict[str, TaskSpec] = {
    t.name: t for t in _ADROIT + _metaworld_tasks() + _maniskill_tasks() + _dmc_tasks()
}


def list_tasks(suite: str | None = None) -> list[str]:
    """All task names, optionally of one suite (``"adroit"``, ``"metaworld"`` or ``"maniskill"``)."""
    suites = sorted({t.suite for t in _REGISTRY.values()})
    if suite is not None and suite not in suites:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {suites}")
    return [name for name, t in _REGISTRY.items() if suite is None or t.suite == suite]


def get_task(name: str) -> TaskSpec:
    """The ``TaskSpec`` of ``name``; :class:`UnknownTaskError` (a ``KeyError``) with close matches otherwise."""
    if isinstance(name, TaskSpec):
        return name
    if name in _REGISTRY:
        return _REGISTRY[name]
    # Accept bare MetaWorld / Adroit names ("door-open-v3", "door") when unambiguous.
    matches = [n for n in _REGISTRY if n.split("/", 1)[1] == name]
    if len(matches) == 1:
        return _REGISTRY[matches[0]]
    if isinstance(name, str) and name.startswith("maniskill/"):
        _maniskill_name_error(name)
    if isinstance(name, str) and name.startswith("dmc/"):
        from envs.dmc_tasks import dmc_name_message

        raise UnknownTaskError(dmc_name_message(name))
    close = difflib.get_close_matches(name, list(_REGISTRY), n=5, cutoff=0.5)
    hint = f" Did you mean one of {close}?" if close else ""
    raise UnknownTaskError(
        f"unknown task {name!r}.{hint} Adroit tasks: {list_tasks('adroit')}; all "
        f"{len(list_tasks('metaworld'))} MetaWorld tasks via envs.list_tasks('metaworld'); ManiSkill tasks: "
        f"{list_tasks('maniskill')}."
    )


def _maniskill_name_error(name: str) -> None:
    """Raise the error for an unregistered ``maniskill/...`` name: an asset-download task or an unknown one."""
    from envs.maniskill_tasks import NEEDS_DOWNLOAD

    env_id = name.split("/", 1)[1]
    if env_id in NEEDS_DOWNLOAD:
        raise TaskUnavailableError(
            f"ManiSkill task {env_id!r} needs assets that mani-skill does not ship ({NEEDS_DOWNLOAD[env_id]}); rl4d "
            "builds only the tasks whose assets come with the package (docs/maniskill.md). With internet access, "
            f"`python -m mani_skill.utils.download_asset {env_id}` fetches them, but rl4d has no workspace box or "
            f"expert for it; registered ManiSkill tasks: {list_tasks('maniskill')}"
        )
    close = difflib.get_close_matches(name, list_tasks("maniskill"), n=3, cutoff=0.5)
    hint = f" Did you mean one of {close}?" if close else ""
    raise UnknownTaskError(f"unknown ManiSkill task {name!r}.{hint} Registered: {list_tasks('maniskill')}")
