"""The DeepMind Control Suite tasks rl4d registers: static facts only (no ``dm_control`` import), read by ``envs.tasks``.

Names are ``dmc/<domain>-<task>`` with dm_control's own domain and task names (``dmc/ball_in_cup-catch`` is the
literature's "cup-catch"). dm_control tasks have rewards, not success flags, so each entry states its success rule
as a reward threshold: ``success = reward >= success_reward`` at that step. Four of the tasks have a binary reward
(1 exactly when the goal condition holds), so the rule is the goal condition itself; cartpole's is smooth.

World frames (metres, z up). Reacher lies in the plane z ~ 0.01 of a 0.6 m square arena (ground z = 0, 4 cm
walls at x, y = +-0.3). Finger and ball_in_cup move in the x-z plane above ground z = 0 (finger: hinge at
(-0.2, 0, 0.4), spinner at (0.2, 0, 0.4); cup hangs from (0, 0, 0.6), ball on a 0.3 m string). Cartpole: floor
z = -0.05, rails at z = 1 for x in +-2, cart within x = +-1.8 (+-0.2 half width), a 1 m pole. Each box drops the
ground/floor, the walls and the skybox and keeps every moving part and the target.

``agent_pos`` is the proprioception of the actuated joints only (the joints the actuators drive), positions then
velocities; the object (spinner, pole, ball) and the target come from vision, as in the other suites. Episode
lengths are rl4d's (dm_control's own limit is 1000 steps): long enough for the scripted experts to reach the goal
and hold it to the final step (the eval protocol reads success there).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # envs.tasks imports this module; TaskSpec is imported where the specs are built
    from envs.tasks import TaskSpec

SUITE = "dmc"


@dataclasses.dataclass(frozen=True)
class DMCTask:
    """One registered dm_control task.

    Attributes:
        domain, task: dm_control's ``suite.load(domain, task)`` names.
        camera: the scene camera used by default.
        box_min, box_max: point-cloud crop box corners (world frame, metres).
        instruction: a short language instruction.
        max_episode_steps: rl4d's episode length (control steps).
        action_dim: actuators (dm_control's actions are already in ``[-1, 1]``).
        joints: the actuated joints whose qpos then qvel form ``agent_pos``.
        success_reward: ``success = reward >= success_reward``.
        success_rule: the rule in words (docs and the task registry).
    """

    domain: str
    task: str
    camera: str
    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    instruction: str
    max_episode_steps: int
    action_dim: int
    joints: tuple[str, ...]
    success_reward: float
    success_rule: str

    @property
    def name(self) -> str:
        return f"{SUITE}/{self.domain}-{self.task}"

    def __post_init__(self) -> None:
        if not all(lo < hi for lo, hi in zip(self.box_min, self.box_max)):
            raise ValueError(f"{self.name}: box_min must be below box_max, got {self.box_min} / {self.box_max}")
        if not 0.0 < self.success_reward <= 1.0:
            raise ValueError(f"{self.name}: success_reward must be in (0, 1], got {self.success_reward}")


_REACHER_BOX = ((-0.28, -0.28, 0.005), (0.28, 0.28, 0.1))
_REACHER_RULE = "reward >= 1: the fingertip touches the target sphere (dm_control's binary reward)"
_FINGER_BOX = ((-0.6, -0.1, 0.01), (0.45, 0.1, 0.8))
_CUP_BOX = ((-0.5, -0.1, 0.01), (0.5, 0.1, 0.9))
_CARTPOLE_BOX = ((-2.1, -0.2, -0.04), (2.1, 0.2, 2.1))

DMC_TASKS: tuple[DMCTask, ...] = (
    DMCTask("reacher", "easy", "fixed", *_REACHER_BOX, "move the fingertip onto the red target", 200, 2,
            ("shoulder", "wrist"), 1.0, _REACHER_RULE),
    DMCTask("reacher", "hard", "fixed", *_REACHER_BOX, "move the fingertip onto the small red target", 200, 2,
            ("shoulder", "wrist"), 1.0, _REACHER_RULE),
    DMCTask("finger", "turn_easy", "cam0", *_FINGER_BOX, "turn the spinner until its tip reaches the red target",
            200, 2, ("proximal", "distal"), 1.0,
            "reward >= 1: the spinner's tip is inside the target (dm_control's binary reward)"),
    DMCTask("finger", "spin", "cam0", *_FINGER_BOX, "flick the spinner so that it keeps spinning fast", 200, 2,
            ("proximal", "distal"), 1.0,
            "reward >= 1: the spinner turns faster than 15 rad/s (dm_control's binary reward)"),
    DMCTask("cartpole", "swingup", "fixed", *_CARTPOLE_BOX, "swing the pole up and balance it above the cart",
            500, 1, ("slider",), 0.8,
            "reward >= 0.8: pole near upright, cart near the centre, slow and with small force (smooth reward)"),
    DMCTask("ball_in_cup", "catch", "cam0", *_CUP_BOX, "swing the ball up and catch it in the cup", 200, 2,
            ("cup_x", "cup_z"), 1.0, "reward >= 1: the ball is inside the cup (dm_control's binary reward)"),
)

_BY_NAME = {t.name: t for t in DMC_TASKS}


def dmc_task(name: str) -> DMCTask:
    """The :class:`DMCTask` of a registered ``dmc/<domain>-<task>`` name (``KeyError`` otherwise)."""
    if name not in _BY_NAME:
        raise KeyError(f"{name!r} is not a registered dm_control task; registered: {sorted(_BY_NAME)}")
    return _BY_NAME[name]


def dmc_tasks() -> list[TaskSpec]:
    """The registered dm_control tasks as ``TaskSpec``s (``env_id`` = ``"<domain>/<task>"``)."""
    from envs.tasks import TaskSpec

    return [
        TaskSpec(
            t.name, SUITE, f"{t.domain}/{t.task}", t.camera, t.box_min, t.box_max, t.instruction,
            t.max_episode_steps, t.action_dim, 2 * len(t.joints),
            f"{2 * len(t.joints)}: qpos then qvel of the actuated joints {list(t.joints)}; success: {t.success_rule}",
        )
        for t in DMC_TASKS
    ]


def dmc_name_message(name: str) -> str:
    """The one-line error for an unregistered ``dmc/...`` name: a dm_control task rl4d has no entry for, or no
    dm_control task at all; both name the registered tasks."""
    import difflib

    registered = sorted(_BY_NAME)
    key = name.split("/", 1)[1] if "/" in name else name
    domain, _, task = key.partition("-")
    close = difflib.get_close_matches(name, registered, n=3, cutoff=0.5)
    hint = f" Did you mean one of {close}?" if close else ""
    if (domain, task) in _suite_tasks():
        return (f"dm_control task {domain}-{task} exists but rl4d has no workspace box, camera or success rule for "
                f"it (envs/dmc_tasks.py).{hint} Registered dm_control tasks: {registered}")
    return f"unknown dm_control task {name!r} (names are dmc/<domain>-<task>).{hint} Registered: {registered}"


def _suite_tasks() -> set[tuple[str, str]]:
    """Every ``(domain, task)`` of the installed dm_control suite (empty if dm_control is missing)."""
    try:
        from dm_control import suite
    except ImportError:  # pragma: no cover - dm_control is a dependency
        return set()
    return set(suite.ALL_TASKS)
