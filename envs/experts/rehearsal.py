"""Rehearsal: play a stochastic controller's whole episode on the simulator first, keep a run that succeeds.

A sampling planner (the pen MPC) succeeds on a fraction of episodes, and which ones depends on its random draws
as much as on the episode. The simulator is deterministic, so a whole episode can be tried privately and then
replayed exactly: at reset, :class:`Rehearsal` saves the simulator's integration state, runs the inner controller
for ``episode_steps`` steps through the task's own step function (``sim.gym_env.step``, so a rehearsal is the
episode itself, bit for bit), restores the state, and repeats with a fresh controller seed until a rehearsal ends
in success (at most ``attempts`` rehearsals). The real episode then plays that rehearsal's actions back. If none
succeeds, the real episode runs the inner controller live with one more seed: one more independent try, free.

Playback checks the simulator against the rehearsal every step and hands over to the live controller (reset with
the live try's seed, so still deterministic) if they ever differ; ``extras()["rehearsal"]`` says which attempt is
playing (1..attempts) or 0 when the controller runs live. Like any expert this reads privileged state: it needs
the simulator handle's ``gym_env`` (rl4d's MuJoCo tasks) and costs up to ``attempts`` episodes of planning. A
caller may query the same state twice (TorchRL's Collector calls the policy once on the reset state while it
sets up); that repeats the action without advancing playback.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import numpy as np

from envs.experts.base import Controller

__all__ = ["Rehearsal"]

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION  # qpos, qvel, act, time, ctrl, applied forces, warm start, ...


class Rehearsal(Controller):
    """Wraps ``inner``: up to ``attempts`` private rehearsals of ``episode_steps`` steps, then exact playback.

    ``keep(success_flags)`` decides whether a rehearsal is played back, from its per-step ``success`` flags
    (default: success at the last step, the stricter of the evaluation's two criteria, see ``EvalConfig.end_at_success``).
    """

    def __init__(self, inner: Controller, episode_steps: int, attempts: int = 3,
                 keep: Callable[[Sequence[bool]], bool] = lambda flags: bool(flags[-1])):
        if attempts < 1 or episode_steps < 1:
            raise ValueError(f"need attempts >= 1 and episode_steps >= 1, got {attempts} and {episode_steps}")
        self.inner, self.episode_steps, self.attempts, self.keep = inner, int(episode_steps), int(attempts), keep
        self.extra_specs = {**inner.extra_specs, "rehearsal": (1,)}
        self.attempts_per_demo = 3  # a rehearsed episode fails only if every rehearsal and the live try fail

    def reset(self, sim: Any, seed: int) -> None:
        m, d = sim.model, sim.data
        start = np.empty(mujoco.mj_stateSize(m, _STATE))
        mujoco.mj_getState(m, d, start, _STATE)
        seeds = np.random.SeedSequence([int(seed), 0x4E4EA125]).generate_state(self.attempts + 1)
        self.playback: list[tuple[np.ndarray, dict, np.ndarray]] | None = None
        self.attempt, self.step_index, self.tried = 0, 0, 0
        self.live_seed = int(seeds[-1])
        for attempt in range(1, self.attempts + 1):
            self.tried = attempt
            record, succeeded = self._rehearse(sim, int(seeds[attempt - 1]))
            mujoco.mj_setState(m, d, start, _STATE)
            mujoco.mj_forward(m, d)
            if succeeded:
                self.playback, self.attempt = record, attempt
                return
        self.inner.reset(sim, self.live_seed)  # nothing succeeded: one live try with a fresh seed

    def _rehearse(self, sim: Any, seed: int) -> tuple[list, bool]:
        """One private episode; ``([(qpos before, extras, action)] per step, whether to keep it)``."""
        self.inner.reset(sim, seed)
        record, flags = [], []
        for _ in range(self.episode_steps):
            qpos = sim.data.qpos.copy()
            action = self._as_env_action(self.inner.act(sim))
            record.append((qpos, self.inner.extras(), action))
            _, _, _, _, info = sim.gym_env.step(action.astype(np.float64))
            flags.append(bool(info.get("success", False)))
        return record, self.keep(flags)

    @staticmethod
    def _as_env_action(action: np.ndarray) -> np.ndarray:
        """The action exactly as the env will receive it (``ExpertPolicy`` clips and casts to float32)."""
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def act(self, sim: Any) -> np.ndarray:
        if self.playback is not None:
            # The next rehearsed state, or the last one again: a caller may query the same state twice (TorchRL's
            # Collector runs the policy once on the reset state while it sets up), which must not advance playback.
            for index in (self.step_index, self.step_index - 1):
                if 0 <= index < len(self.playback) and np.array_equal(self.playback[index][0], sim.data.qpos):
                    _, self._extras, action = self.playback[index]
                    self.step_index = index + 1
                    return action
            # Diverged from the rehearsal (or ran past it): continue live from here.
            self.playback, self.attempt = None, 0
            self.inner.reset(sim, self.live_seed)
        return self.inner.act(sim)

    def extras(self) -> dict[str, np.ndarray]:
        extras = dict(self._extras) if self.playback is not None else dict(self.inner.extras())
        extras["rehearsal"] = np.array([float(self.attempt)], dtype=np.float32)
        return extras
