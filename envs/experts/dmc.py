"""Scripted experts for dm_control tasks where a closed-form controller works: reacher and cartpole swing-up.

* ``dmc/reacher-easy`` / ``dmc/reacher-hard``: two-link inverse kinematics puts the fingertip on the target
  (the elbow solution nearer the current pose), a joint-space PD controller drives the arm there and holds it.
* ``dmc/cartpole-swingup``: energy pumping (Astrom & Furuta 2000) swings the pole up, with a spring-damper that
  keeps the cart near the centre of the rail; near upright an infinite-horizon discrete LQR balances it. The LQR
  gain comes from the task's own MuJoCo model, linearised at the upright rest state with ``mjd_transitionFD``, so
  no physical constant is typed in here.

Both read privileged state through the ``DMCSim`` handle (``sim.model`` / ``sim.data``: raw mujoco structs) and
return actions in ``[-1, 1]`` (dm_control's own action range). No randomness: ``seed`` is unused.
finger-turn_easy and ball_in_cup-catch get state experts trained with TorchRL's SAC instead
(``envs/experts/dmc_learned.py``, ``recipes/train_state_expert.py``).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import mujoco
import numpy as np

from envs.experts.base import Controller, register_expert
from envs.experts.control import name_ids

#: Bumped whenever an expert's behaviour changes; part of the demo cache key (``envs/demos.py``).
EXPERT_VERSION = {"dmc/reacher-easy": "dmc-reacher-1", "dmc/reacher-hard": "dmc-reacher-1",
                  "dmc/cartpole-swingup": "dmc-cartpole-1"}


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) wrapped to ``[-pi, pi)``."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


class ReacherController(Controller):
    """Two-link IK to the target + joint PD (``u = kp * (q_des - q) - kd * qdot``, clipped to ``[-1, 1]``).

    Link lengths are read from the model (the hand body's and the finger body's offsets), the target from the
    ``target`` geom (dm_control moves it at every reset).
    """

    def __init__(self, model: mujoco.MjModel, kp: float = 6.0, kd: float = 0.4):
        self.kp, self.kd = float(kp), float(kd)
        hand, finger = name_ids(model, mujoco.mjtObj.mjOBJ_BODY, ["hand", "finger"])
        self.l1 = float(np.linalg.norm(model.body_pos[hand][:2]))
        self.l2 = float(np.linalg.norm(model.body_pos[finger][:2]))
        self._target = int(name_ids(model, mujoco.mjtObj.mjOBJ_GEOM, ["target"])[0])
        joints = name_ids(model, mujoco.mjtObj.mjOBJ_JOINT, ["shoulder", "wrist"])
        self._qpos = model.jnt_qposadr[joints]
        self._qvel = model.jnt_dofadr[joints]

    def reset(self, sim: Any, seed: int) -> None:
        pass

    def joint_target(self, q: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
        """IK ``[2]`` (shoulder, wrist) placing the fingertip at ``target_xy``; the solution nearest ``q``."""
        l1, l2 = self.l1, self.l2
        dist = float(np.clip(np.linalg.norm(target_xy), abs(l1 - l2) + 1e-6, l1 + l2 - 1e-6))
        cos_elbow = (dist**2 - l1**2 - l2**2) / (2.0 * l1 * l2)
        best = None
        for elbow in (math.acos(np.clip(cos_elbow, -1.0, 1.0)), -math.acos(np.clip(cos_elbow, -1.0, 1.0))):
            shoulder = math.atan2(target_xy[1], target_xy[0]) - math.atan2(l2 * math.sin(elbow),
                                                                           l1 + l2 * math.cos(elbow))
            candidate = np.array([q[0] + wrap_angle(shoulder - q[0]), elbow])
            if best is None or np.abs(candidate - q).sum() < np.abs(best - q).sum():
                best = candidate
        return best

    def act(self, sim: Any) -> np.ndarray:
        data = sim.data
        q, qd = data.qpos[self._qpos], data.qvel[self._qvel]
        q_des = self.joint_target(q, data.geom_xpos[self._target][:2])
        return np.clip(self.kp * (q_des - q) - self.kd * qd, -1.0, 1.0).astype(np.float32)


class CartpoleSwingupController(Controller):
    """Energy-pumping swing-up, then LQR balance once the pole is within ``balance_deg`` of upright.

    Pole angle ``theta`` (hinge qpos) is 0 upright. Swing-up: ``u = k_e (E - E_t) sign(theta_dot cos theta)``
    minus a cart spring-damper, with ``E`` the pole's mechanical energy (0 upright at rest) and ``E_t`` a little
    above it (joint damping drains energy on the way up); balance: ``u = -K [x, theta, x_dot, theta_dot]`` from the
    discrete LQR of the model linearised at upright.
    """

    def __init__(self, model: mujoco.MjModel, k_energy: float = 5.0, energy_target: float = 0.1,
                 balance_deg: float = 20.0, k_center: float = 0.5, d_center: float = 0.5):
        self.k_energy, self.k_center, self.d_center = float(k_energy), float(k_center), float(d_center)
        self.energy_target = float(energy_target)
        self.cos_balance = math.cos(math.radians(balance_deg))
        slider, hinge = name_ids(model, mujoco.mjtObj.mjOBJ_JOINT, ["slider", "hinge_1"])
        self._qpos = model.jnt_qposadr[[slider, hinge]]
        self._qvel = model.jnt_dofadr[[slider, hinge]]
        pole = int(model.jnt_bodyid[hinge])
        self.mass = float(model.body_mass[pole])
        self.inertia = float(model.body_inertia[pole][1] + self.mass * np.sum(model.body_ipos[pole] ** 2))
        self.com = float(np.linalg.norm(model.body_ipos[pole]))
        self.gravity = float(-model.opt.gravity[2])
        self.gain = self._lqr_gain(model)

    def _lqr_gain(self, model: mujoco.MjModel) -> np.ndarray:
        """Discrete LQR gain ``[1, 4]`` (state ``[x, theta, x_dot, theta_dot]``) at the upright rest state."""
        from scipy.linalg import solve_discrete_are

        model = copy.deepcopy(model)  # mjd_transitionFD has no RK4 (cartpole's integrator): linearise with Euler
        model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        data = mujoco.MjData(model)
        mujoco.mj_resetData(model, data)
        mujoco.mj_forward(model, data)
        nv, nu = model.nv, model.nu
        a = np.zeros((2 * nv, 2 * nv))
        b = np.zeros((2 * nv, nu))
        mujoco.mjd_transitionFD(model, data, 1e-6, True, a, b, None, None)
        q_cost = np.diag([1.0, 10.0, 0.1, 0.1])
        r_cost = np.eye(nu) * 0.1
        p = solve_discrete_are(a, b, q_cost, r_cost)
        return np.linalg.solve(r_cost + b.T @ p @ b, b.T @ p @ a)

    def reset(self, sim: Any, seed: int) -> None:
        pass

    def act(self, sim: Any) -> np.ndarray:
        data = sim.data
        x, theta = data.qpos[self._qpos]
        x_dot, theta_dot = data.qvel[self._qvel]
        theta = float(wrap_angle(theta))
        if math.cos(theta) > self.cos_balance:
            u = -self.gain @ np.array([x, theta, x_dot, theta_dot])
        else:
            energy = 0.5 * self.inertia * theta_dot**2 + self.mass * self.gravity * self.com * (math.cos(theta) - 1.0)
            pump = self.k_energy * (energy - self.energy_target) * np.sign(theta_dot * math.cos(theta))
            u = np.array([pump - self.k_center * x - self.d_center * x_dot])
        return np.clip(u, -1.0, 1.0).astype(np.float32)


def _reacher(task_name: str, env: Any) -> ReacherController:
    from envs.experts.base import get_sim

    return ReacherController(get_sim(env).model)


def _cartpole(task_name: str, env: Any) -> CartpoleSwingupController:
    from envs.experts.base import get_sim

    return CartpoleSwingupController(get_sim(env).model)


register_expert("dmc/reacher-easy", _reacher)
register_expert("dmc/reacher-hard", _reacher)
register_expert("dmc/cartpole-swingup", _cartpole)
