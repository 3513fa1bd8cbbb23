"""ManiSkill3 experts: the motion-planning solutions shipped with ``mani_skill`` as :class:`Controller`s.

``mani_skill.examples.motionplanning.panda.solutions`` holds one ``solve(env, seed)`` per task: a sequential
program that plans with mplib (screw motions, RRT) from the live robot state and calls ``env.step(qpos_target)``
until the task is done. rl4d's experts must instead answer one action per ``act`` call, inside a TorchRL
``Collector`` that steps the env itself. :class:`MotionPlanningController` bridges the two without re-implementing
any planner: it runs ``solve`` in a worker thread on a stand-in env whose ``step`` hands the action to ``act`` and
waits until rl4d's env has executed it. The two threads take strict turns (one runs while the other waits), so the
solution plans from exactly the states the episode visits and nothing touches the simulator concurrently.

* ``solve`` calls ``env.reset(seed)`` first: the stand-in ignores it (rl4d already reset the episode).
* When ``solve`` returns (done, or its planner found no path), the expert holds its last action (the final joint
  targets and gripper command) for the rest of the episode; success is what the env reports.
* A new episode (``reset``) abandons a solution still running: its next ``step`` raises inside the worker, which
  then ends.

The solutions need ``numpy<2`` (mplib 0.1.1 crashes under numpy 2): :func:`_solver` checks it before mplib is
imported. Tasks with a solution that works here are registered in :data:`SOLUTIONS`.
"""

from __future__ import annotations

import queue
import threading
from typing import Any, ClassVar

import numpy as np

from envs.experts.base import Controller, register_expert

#: Bumped whenever expert behaviour changes; part of the demo cache key (``envs/demos.py``).
EXPERT_VERSION = "maniskill-motionplanning-3"
# -3: agent_pos ends with the goal position on the tasks whose goal the cloud barely or never shows
# (envs/maniskill_tasks.py: GOAL_ACTORS).
# -2: a single-process collection's first episode no longer starts one planned step ahead (the Collector's probe call
# of the stateful expert before the rollout, fixed by ExpertPolicy.spec).
#: rl4d task -> the name of its ``solve`` function in ``mani_skill.examples.motionplanning.panda.solutions``.
SOLUTIONS = {
    "maniskill/PickCube-v1": "solvePickCube",
    "maniskill/PushCube-v1": "solvePushCube",
    "maniskill/StackCube-v1": "solveStackCube",
    "maniskill/PegInsertionSide-v1": "solvePegInsertionSide",
    "maniskill/PlugCharger-v1": "solvePlugCharger",
}
_TIMEOUT_S = 600.0  # one planning call never takes this long; a stuck worker is an error, not a hang


class _Abandoned(Exception):
    """Raised inside the worker when the episode it was solving has ended."""


def _solver(name: str) -> Any:
    import numpy

    if int(numpy.__version__.split(".")[0]) >= 2:
        from envs.tasks import TaskUnavailableError

        raise TaskUnavailableError(
            f"ManiSkill's motion planner (mplib 0.1.1) crashes with numpy {numpy.__version__}: it needs numpy<2 "
            "(`pip install 'numpy<2'`; scripts/install.sh pins it)"
        )
    from mani_skill.examples.motionplanning.panda import solutions

    return getattr(solutions, name)


class _SteppedEnv:
    """The env ``solve`` sees: the real ManiSkill env, except that ``reset`` is a no-op and ``step`` is a hand-off
    to the controller (the rl4d env executes the action, then ``step`` returns)."""

    def __init__(self, controller: MotionPlanningController, base_env: Any) -> None:
        self._controller, self._base = controller, base_env

    @property
    def unwrapped(self) -> Any:
        return self._base

    def reset(self, *args: Any, **kwargs: Any) -> None:
        return None

    def step(self, action: Any) -> tuple:
        return self._controller._hand_over(np.asarray(action, dtype=np.float64))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._base, name)


class MotionPlanningController(Controller):
    """One ManiSkill motion-planning solution driving the episode, one action per :meth:`act` (see the module
    docstring). Actions are the solution's ``pd_joint_pos`` targets scaled to ``[-1, 1]``."""

    #: PlugCharger's and PegInsertionSide's solutions succeed ~50 % of the time (docs/maniskill.md).
    attempts_per_demo: ClassVar[int] = 4

    def __init__(self, solve: Any) -> None:
        self.solve = solve
        self._worker: threading.Thread | None = None
        self._to_main: queue.Queue = queue.Queue(maxsize=1)
        self._to_worker: queue.Queue = queue.Queue(maxsize=1)
        self._sim: Any = None
        self._last_action: np.ndarray | None = None
        self._awaiting_result = False
        self.finished = False
        self.error: BaseException | None = None

    # ------------------------------------------------------------------ worker side
    def _hand_over(self, env_action: np.ndarray) -> tuple:
        self._to_main.put(("action", env_action))
        message = self._to_worker.get()
        if message is _Abandoned:
            raise _Abandoned()
        return message

    def _run(self, stepped: _SteppedEnv) -> None:
        try:
            self.solve(stepped, seed=None, debug=False, vis=False)
            self._to_main.put(("done", None))
        except _Abandoned:
            pass
        except Exception as err:  # noqa: BLE001 - a planner failure ends the solution, the episode goes on
            self._to_main.put(("error", err))

    # ------------------------------------------------------------------ controller side
    def _stop_worker(self) -> None:
        if self._worker is not None and self._worker.is_alive():
            if self._awaiting_result:
                self._to_worker.put(_Abandoned)
            self._worker.join(timeout=_TIMEOUT_S)
        self._worker = None
        self._to_main, self._to_worker = queue.Queue(maxsize=1), queue.Queue(maxsize=1)
        self._awaiting_result = False

    def reset(self, sim: Any, seed: int) -> None:
        self._stop_worker()
        self._sim, self.finished, self.error = sim, False, None
        self._last_action = None
        self._worker = threading.Thread(target=self._run, args=(_SteppedEnv(self, sim.gym_env),), daemon=True)
        self._worker.start()

    def act(self, sim: Any) -> np.ndarray:
        if not self.finished:
            if self._awaiting_result:  # the env has executed the previous action: let the solution go on
                info = sim.last_info
                self._to_worker.put((None, None, info.get("success"), False, info))
                self._awaiting_result = False
            kind, payload = self._to_main.get(timeout=_TIMEOUT_S)
            if kind == "action":
                self._last_action = payload
                self._awaiting_result = True
            else:
                self.finished, self.error = True, payload
                self._worker.join(timeout=_TIMEOUT_S)
        if self._last_action is None:  # the solution ended before its first step: hold the current pose
            qpos = sim.gym_env.agent.robot.get_qpos()[0].cpu().numpy().astype(np.float64)
            self._last_action = np.concatenate([qpos[: sim.task.action_dim - 1], [1.0]])
        return sim.from_env_action(self._last_action).astype(np.float32)


def _factory(task_name: str, env: Any) -> MotionPlanningController:
    return MotionPlanningController(_solver(SOLUTIONS[task_name]))


for _task in SOLUTIONS:
    register_expert(_task, _factory)
