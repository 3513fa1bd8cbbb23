"""Pen expert: sampling model-predictive control on a copy of the MuJoCo model (privileged state).

No scripted re-orientation works for the pen (median needed rotation ~86 deg, tolerance ~18 deg), so each env step
this expert samples ``samples`` action plans over ``horizon`` env steps around its previous plan, rolls them out on
a private model copy with ``mujoco.rollout``, refits the plan to the best ones and executes its first action; the
refitted plan, shifted one step, warm starts the next step.

Plans are piecewise-linear splines with ``knots`` knots in normalised action space ``[-1, 1]``.

The planning model must match the env's physics: with one 0.01 s step per env step (``plan_substeps=1``) the pen's
predicted rotation after 15 steps is off by ~0.06 rad, as large as the spread between the sampled plans, so the
ranking was mostly model error (0/6 final successes, 4 drops on seeds 2000-2005). The default plans with the env's
own 0.002 s step (``plan_substeps=5``) but drops noslip (no measurable effect here) and caps the Newton solver at
``plan_solver_iterations=5`` (warm-started from the live ``qacc_warmstart``): pen pose error < 1e-4 rad/m over 15
steps, 2-4x the cost of the coarse model. On the same seeds (raw gym seeds 2000-2005 plus the first four
episodes of eval seed 1000) the coarse model got 1/10 final successes with 7 drops, this one 4/10 with 3 drops.
With 24 samples x 1 iteration, ``recipes/eval_expert.py`` (seeds 1000 and 1010, 10 episodes each) gave 2/20 =
10%; the default now samples 48 plans and refits twice per step (4x the rollouts): 7/20 = 35% (6/10 and 1/10) on
the same episodes, 55-61 s per episode on the shared 2-core CPU. The pen is usually turned within ~20-70 steps;
the failures are drops while turning (the rotation trades away the distance term; seeds needing >100 deg) and
turns that stall at alignment ~0.8. More samples alone did not fix those (96 x 2: still 0/2 on raw gym seeds 1002
and 1003). ``plan_threads > 1`` spreads the rollouts over threads (same results, for machines with free cores).

Holding (``hold_after``): once the pen has met the success test for ``hold_after`` consecutive steps with
alignment >= ``hold_enter``, the expert repeats its last action instead of planning -- the servos keep the grasp
and the pen rests -- and plans again (warm-started from a constant plan at the held action) if the alignment falls
below ``hold_exit`` or the pen leaves the zone. Success rate is unchanged (3/6 with or without it on raw seeds
2000-2005) but successful episodes cost 2-4x less (11-27 s instead of 46-52 s), and demos record a still hand
instead of sampling noise. A dropped pen (below the palm) is not planned for either: no plan brings it back.

Cost per rollout step (weighted 1 -> 3 over the horizon): ``(1 - axis alignment) + 3 d + 3000 max(d - 0.02, 0)^2
+ 20 [pen dropped]`` with ``d`` the pen's distance to its zone, plus ``smooth * |plan knot step|^2``.
Pen pose comes straight from its six joints: the zone is the pen body's rest position, so ``d = |translation|``,
and its axis is ``R0 Rx(a) Ry(b) e_z``.

The registered ``adroit/pen`` expert is this planner inside :class:`envs.experts.rehearsal.Rehearsal`: which
episodes the planner wins depends on its random draws as much as on the goal, so it plays each episode privately
up to 3 times (exactly: the env's own step on the live simulator, state restored after) and plays back the first
that ends at the goal, or runs live with a fresh seed if none does.

Deterministic given the seed passed to :meth:`PenMpcExpert.reset` (numpy ``Generator``; each rollout is
independent, so threading does not change results). Tried without gain (seeds 2000-2005, exact model): a "hold"
cost on the pen's angular and linear velocity once aligned (0/6), a bonus for in-success states (1/6); the angle
(arccos) instead of 1 - cos as the alignment cost (1/6 on six seeds the default planner failed, vs 2/5 for 48 x 2).
"""

from __future__ import annotations

import copy
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np

from envs.experts.base import Controller
from envs.experts.control import site_pose

__all__ = ["PenMpcExpert"]


class PenMpcExpert(Controller):
    """Sampling MPC for ``AdroitHandPen-v1``. Budget: ``samples`` rollouts of ``horizon`` env steps per step."""

    extra_specs = {"plan_cost": (1,), "holding": (1,)}
    attempts_per_demo = 8  # ~35 % of episodes succeed: 10 demos need ~29 tries, 80 makes running short unlikely

    def __init__(
        self,
        model: mujoco.MjModel,
        samples: int = 48,
        horizon: int = 20,
        knots: int = 4,
        noise: float = 0.3,
        elites: int = 4,
        iterations: int = 2,
        plan_substeps: int = 5,
        smooth: float = 0.05,
        action_filter: float = 1.0,
        plan_noslip: int = 0,
        plan_threads: int = 1,
        plan_solver_iterations: int | None = 5,
        hold_after: int | None = 10,
        hold_enter: float = 0.975,
        hold_exit: float = 0.965,
    ):
        if samples < 2 or horizon < 2 or knots < 2 or not 1 <= elites <= samples:
            raise ValueError(
                f"need samples >= 2, horizon >= 2, knots >= 2, 1 <= elites <= samples; got samples={samples}, "
                f"horizon={horizon}, knots={knots}, elites={elites}"
            )
        if hold_after is not None and (hold_after < 1 or not 0.95 < hold_exit < hold_enter <= 1.0):
            raise ValueError(f"need hold_after >= 1 and 0.95 < hold_exit < hold_enter <= 1 (0.95 = the env's success "
                             f"alignment); got hold_after={hold_after}, hold_exit={hold_exit}, hold_enter={hold_enter}")
        if not 0.0 < action_filter <= 1.0:
            raise ValueError(f"action_filter is the low-pass weight of the new action, in (0, 1]; got {action_filter}")
        self.samples, self.horizon, self.knots = samples, horizon, knots
        self.noise, self.elites, self.iterations = noise, elites, iterations
        self.smooth, self.action_filter = smooth, action_filter
        self.hold_after, self.hold_enter, self.hold_exit = hold_after, hold_enter, hold_exit
        self.frame_skip = 5
        self.plan_substeps = plan_substeps
        self.plan_model = copy.deepcopy(model)
        self.plan_model.opt.timestep = model.opt.timestep * self.frame_skip / plan_substeps
        self.plan_model.opt.noslip_iterations = plan_noslip
        if plan_solver_iterations is not None:
            self.plan_model.opt.iterations = plan_solver_iterations
        self.plan_datas = [mujoco.MjData(self.plan_model) for _ in range(plan_threads)]
        self.nu = model.nu
        lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
        self.ctrl_mean, self.ctrl_half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.state = np.zeros(mujoco.mj_stateSize(model, self.spec))
        pen_joints = [model.joint(n) for n in ("OBJTx", "OBJTy", "OBJTz", "OBJRx", "OBJRy")]
        self.pen_qadr = np.array([int(j.qposadr[0]) for j in pen_joints])
        body = model.body("Object")
        r0 = np.zeros(9)
        mujoco.mju_quat2Mat(r0, body.quat)
        self.r0 = r0.reshape(3, 3)
        # Interpolation matrix: plan actions [H, nu] = W [H, K] @ knots [K, nu] (piecewise linear in time).
        t = np.linspace(0.0, knots - 1, horizon)
        self.interp = np.maximum(0.0, 1.0 - np.abs(t[:, None] - np.arange(knots)[None, :]))
        self.weights = np.linspace(1.0, 3.0, horizon)

    def reset(self, sim: Any, seed: int) -> None:
        m, d = sim.model, sim.data
        self.rng = np.random.default_rng(seed)
        # The env re-draws the target pen's orientation at every reset by editing model.body_quat, and the target
        # has a colliding capsule: the planning model must see this episode's target, not the one it was built with.
        self.plan_model.body_pos[:] = m.body_pos
        self.plan_model.body_quat[:] = m.body_quat
        top, _ = site_pose(m, d, "target_top")
        bottom, _ = site_pose(m, d, "target_bottom")
        goal = (top - bottom) / np.linalg.norm(top - bottom)
        self.goal_local = self.r0.T @ goal  # desired axis in the pen body's rest frame
        self.plan = np.zeros((self.knots, self.nu))
        self.prev_action = None
        self.last_cost = 0.0
        self.success_streak = 0
        self.held_action: np.ndarray | None = None

    def _pen_pose(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(translation [..., 3], axis alignment with the goal [...], distance to the zone [...])`` from ``qpos``."""
        t = qpos[..., self.pen_qadr[:3]]
        a, b = qpos[..., self.pen_qadr[3]], qpos[..., self.pen_qadr[4]]
        axis = np.stack([np.sin(b), -np.sin(a) * np.cos(b), np.cos(a) * np.cos(b)], axis=-1)
        return t, axis @ self.goal_local, np.linalg.norm(t, axis=-1)

    def _dropped(self, t: np.ndarray) -> np.ndarray:
        """Whether the pen (translation ``t [..., 3]`` from its rest pose) has fallen below the palm."""
        return 0.25 + (t @ self.r0.T)[..., 2] < 0.075

    def _costs(self, qpos: np.ndarray) -> np.ndarray:
        """Stage costs ``[N, H]`` from planning-model positions ``[N, H, nq]`` (one per env step)."""
        t, align, dist = self._pen_pose(qpos)
        return (1.0 - align) + 3.0 * dist + 3000.0 * np.maximum(dist - 0.02, 0.0) ** 2 + 20.0 * self._dropped(t)

    def _evaluate(self, plans: np.ndarray) -> np.ndarray:
        """Total cost ``[N]`` of knot plans ``[N, K, nu]`` rolled out from the saved state."""
        actions = np.clip(np.einsum("hk,nku->nhu", self.interp, plans), -1.0, 1.0)
        ctrl = self.ctrl_mean + actions * self.ctrl_half
        ctrl = np.repeat(ctrl, self.plan_substeps, axis=1)  # [N, H * substeps, nu]
        states, _ = mujoco.rollout.rollout(
            self.plan_model, self.plan_datas, self.state[None], ctrl, initial_warmstart=self.warmstart[None]
        )
        states = states[:, self.plan_substeps - 1 :: self.plan_substeps]
        cost = self._costs(states[..., 1 : 1 + self.plan_model.nq]) @ self.weights
        steps = np.diff(plans, axis=1)
        return cost + self.smooth * np.square(steps).sum(axis=(1, 2))

    def _hold(self, qpos: np.ndarray) -> np.ndarray | None:
        """The action to repeat (the pen held at the goal, or dropped), or None to plan (updates the hold state)."""
        if self.prev_action is None:
            return None
        t, align, dist = self._pen_pose(qpos)
        if self._dropped(t):
            return self.prev_action  # out of the hand: no plan brings it back, so stop spending rollouts on it
        if self.hold_after is None:
            return None
        if self.held_action is not None:
            if align >= self.hold_exit and dist < 0.06:
                return self.held_action
            # Drifting towards the success border: plan again, warm-started from "keep holding".
            self.plan = np.repeat(self.held_action[None], self.knots, axis=0)
            self.held_action, self.success_streak = None, 0
            return None
        self.success_streak = self.success_streak + 1 if (align > 0.95 and dist < 0.075) else 0
        if self.success_streak >= self.hold_after and align >= self.hold_enter:
            self.held_action = self.prev_action
            return self.held_action
        return None

    def act(self, sim: Any) -> np.ndarray:
        m, d = sim.model, sim.data
        held = self._hold(d.qpos)
        if held is not None:
            return held.astype(np.float32)
        mujoco.mj_getState(m, d, self.state, self.spec)
        self.warmstart = d.qacc_warmstart.copy()
        mean = self.plan
        for _ in range(self.iterations):
            eps = self.rng.normal(0.0, self.noise, size=(self.samples - 1, self.knots, self.nu))
            plans = np.clip(np.concatenate([mean[None], mean[None] + eps]), -1.0, 1.0)
            costs = self._evaluate(plans)
            order = np.argsort(costs, kind="stable")
            best = plans[order[0]]
            mean = plans[order[: self.elites]].mean(axis=0) if self.elites > 1 else best
            self.last_cost = float(costs[order[0]])
        self.plan = best
        action = np.clip(self.interp[0] @ best, -1.0, 1.0)
        if self.prev_action is not None and self.action_filter < 1.0:
            action = self.action_filter * action + (1.0 - self.action_filter) * self.prev_action
        self.prev_action = action
        # Warm start: shift the plan one env step along the spline (knot spacing = (H-1)/(K-1) steps).
        shift = (self.knots - 1) / (self.horizon - 1)
        grid = np.arange(self.knots) + shift
        self.plan = np.stack([np.interp(grid, np.arange(self.knots), best[:, j]) for j in range(self.nu)], axis=1)
        return action.astype(np.float32)

    def extras(self) -> dict[str, np.ndarray]:
        return {"plan_cost": np.array([self.last_cost], dtype=np.float32),
                "holding": np.array([float(self.held_action is not None)], dtype=np.float32)}
