"""Shared building blocks for privileged-state experts on MuJoCo position-servo robots (numpy only).

Why these exist: Adroit's actuators are weak position servos (arm ``force = 500 u - 200 q``, wrist ``10 u - 10 q``,
fingers ``u - q``), so sending a joint target as the action leaves the arm sagging and oscillating. Experts instead
compute a desired joint configuration ``q_des`` and pick the control that makes the servo produce a stiffer,
damped, gravity-compensated torque ``kp (q_des - q) - kd qdot + bias``. Desired configurations for hand poses come
from damped-least-squares IK over a chosen subset of joints.

Pieces:
* :class:`ServoActions` -- joint torque / PD target -> env-normalised action in ``[-1, 1]`` for every actuator.
* :class:`DlsIk` -- position (+ optional orientation) IK of one site over chosen joints, with joint limits,
  limit-aware joint dropping, warm start and a pull toward a nominal posture. Runs on its own scratch ``MjData``.
* :func:`site_pose`, :func:`body_pose`, :func:`rot_z` -- small pose readers / helpers.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

__all__ = ["DlsIk", "ServoActions", "body_pose", "name_ids", "rot_x", "rot_y", "rot_z", "site_pose"]


def name_ids(model: mujoco.MjModel, obj: mujoco.mjtObj, names: Sequence[str]) -> np.ndarray:
    """Ids of named model objects (``mujoco.mjtObj.mjOBJ_JOINT`` etc.); a clear error for unknown names."""
    ids = []
    for n in names:
        i = mujoco.mj_name2id(model, obj, n)
        if i < 0:
            raise KeyError(f"model has no {obj.name[6:].lower()} named {n!r}")
        ids.append(i)
    return np.asarray(ids, dtype=np.int64)


def site_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World position ``[3]`` and rotation matrix ``[3, 3]`` (columns = site axes) of a named site (copies)."""
    sid = name_ids(model, mujoco.mjtObj.mjOBJ_SITE, [name])[0]
    return data.site_xpos[sid].copy(), data.site_xmat[sid].reshape(3, 3).copy()


def body_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World position ``[3]`` and rotation matrix ``[3, 3]`` of a named body (copies)."""
    bid = name_ids(model, mujoco.mjtObj.mjOBJ_BODY, [name])[0]
    return data.xpos[bid].copy(), data.xmat[bid].reshape(3, 3).copy()


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


class ServoActions:
    """Maps desired joint torques onto the env's normalised actions, for actuators that drive single joints.

    MuJoCo's affine servo produces ``force = gain * u + b1 * q + b2 * qdot`` (``gainprm[0]``, ``biasprm[1:3]``).
    Given a torque ``tau`` we solve for ``u``, clip it to ``ctrlrange`` and normalise it the way the Adroit envs
    de-normalise actions: ``a = (u - mean) / half_range``. Arrays below are indexed by actuator ``[nu]``.
    """

    def __init__(self, model: mujoco.MjModel):
        if np.any(model.actuator_trntype != mujoco.mjtTrn.mjTRN_JOINT):
            raise ValueError("ServoActions supports joint-transmission actuators only")
        joints = model.actuator_trnid[:, 0]
        self.qadr = model.jnt_qposadr[joints].copy()  # [nu]
        self.dadr = model.jnt_dofadr[joints].copy()  # [nu]
        self.gain = model.actuator_gainprm[:, 0].copy()
        self.b1 = model.actuator_biasprm[:, 1].copy()
        self.b2 = model.actuator_biasprm[:, 2].copy()
        lo, hi = model.actuator_ctrlrange[:, 0].copy(), model.actuator_ctrlrange[:, 1].copy()
        self.lo, self.hi = lo, hi
        self.mean = 0.5 * (lo + hi)
        self.half = 0.5 * (hi - lo)
        self.jnt_range = model.jnt_range[joints].copy()  # [nu, 2]
        self.nu = model.nu

    def q(self, data: mujoco.MjData) -> np.ndarray:
        """Actuated joint positions ``[nu]``."""
        return data.qpos[self.qadr].copy()

    def qdot(self, data: mujoco.MjData) -> np.ndarray:
        return data.qvel[self.dadr].copy()

    def normalise(self, ctrl: np.ndarray) -> np.ndarray:
        """Raw control ``[nu]`` -> env action in ``[-1, 1]`` (float32)."""
        return np.clip((ctrl - self.mean) / self.half, -1.0, 1.0).astype(np.float32)

    def torque_action(self, data: mujoco.MjData, tau: np.ndarray) -> np.ndarray:
        """The action whose servo force is closest to ``tau`` ``[nu]`` (exact unless the control saturates)."""
        q, qd = data.qpos[self.qadr], data.qvel[self.dadr]
        ctrl = (tau - self.b1 * q - self.b2 * qd) / self.gain
        return self.normalise(np.clip(ctrl, self.lo, self.hi))

    def pd_action(
        self,
        data: mujoco.MjData,
        q_des: np.ndarray,
        kp: np.ndarray | float,
        kd: np.ndarray | float,
        gravity: bool = True,
    ) -> np.ndarray:
        """Action for the torque ``kp (q_des - q) - kd qdot (+ qfrc_bias)`` on each actuated joint.

        ``q_des`` ``[nu]`` is clipped to the joint ranges first; ``qfrc_bias`` (gravity + Coriolis) is the one
        ``mj_forward``/``mj_step`` last computed on ``data``.
        """
        q_des = np.clip(q_des, self.jnt_range[:, 0], self.jnt_range[:, 1])
        q, qd = data.qpos[self.qadr], data.qvel[self.dadr]
        tau = kp * (q_des - q) - kd * qd
        if gravity:
            tau = tau + data.qfrc_bias[self.dadr]
        return self.torque_action(data, tau)

    def target_action(self, q_des: np.ndarray) -> np.ndarray:
        """Plain position-target action (the servo's own equilibrium at ``q_des``): ``u = -b1 q_des / gain``."""
        return self.normalise(-self.b1 * np.asarray(q_des) / self.gain)


class DlsIk:
    """Damped-least-squares IK of one site over a subset of hinge/slide joints.

    Each iteration solves ``min |J dq - e|^2 + damping |dq|^2 + w_nom |q + dq - q_nom|^2`` (``e`` stacks the
    position error and ``rot_weight`` times the world-frame rotation error), limits the step, clips to joint
    ranges, and drops joints that sit on a limit and would be pushed past it (then re-solves without them).
    Kinematics run on a private ``MjData`` so the live simulation is untouched.

    Args:
        model: the MuJoCo model.
        site: name of the controlled site.
        joints: names of the joints IK may move (the others keep their current values).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        site: str,
        joints: Sequence[str],
        damping: float = 1e-3,
        rot_weight: float = 0.3,
        nominal_weight: float = 0.0,
        max_step: float = 0.2,
        iters: int = 40,
        tol: float = 1e-4,
    ):
        self.model = model
        self.scratch = mujoco.MjData(model)
        self.site = int(name_ids(model, mujoco.mjtObj.mjOBJ_SITE, [site])[0])
        jids = name_ids(model, mujoco.mjtObj.mjOBJ_JOINT, joints)
        bad = [n for n, j in zip(joints, jids) if model.jnt_type[j] not in (mujoco.mjtJoint.mjJNT_HINGE,
                                                                            mujoco.mjtJoint.mjJNT_SLIDE)]
        if bad:
            raise ValueError(f"DlsIk supports hinge/slide joints only, got {bad}")
        self.qadr = model.jnt_qposadr[jids].copy()
        self.dadr = model.jnt_dofadr[jids].copy()
        self.lo = model.jnt_range[jids, 0].copy()
        self.hi = model.jnt_range[jids, 1].copy()
        self.damping, self.rot_weight, self.nominal_weight = damping, rot_weight, nominal_weight
        self.max_step, self.iters, self.tol = max_step, iters, tol
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def _controlled_pos(self) -> np.ndarray:
        d = self.scratch
        pos = d.site_xpos[self.site]
        point = getattr(self, "_point", None)
        return pos.copy() if point is None else pos + d.site_xmat[self.site].reshape(3, 3) @ point

    def _error(self, target_pos, target_quat) -> np.ndarray:
        d = self.scratch
        err = [target_pos - self._controlled_pos()]
        if target_quat is not None:
            cur = np.zeros(4)
            mujoco.mju_mat2Quat(cur, d.site_xmat[self.site])
            diff, conj = np.zeros(4), np.zeros(4)
            mujoco.mju_negQuat(conj, cur)
            mujoco.mju_mulQuat(diff, target_quat, conj)
            w = np.zeros(3)
            mujoco.mju_quat2Vel(w, diff, 1.0)  # world-frame rotation vector from current to target
            err.append(self.rot_weight * w)
        return np.concatenate(err)

    def solve(
        self,
        qpos: np.ndarray,
        target_pos: np.ndarray,
        target_rot: np.ndarray | None = None,
        q_init: np.ndarray | None = None,
        q_nominal: np.ndarray | None = None,
        point: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joint values ``[len(joints)]`` placing the site at ``target_pos`` (and rotation matrix ``target_rot``).

        ``qpos`` is the full current ``[nq]`` configuration (fixes every joint IK doesn't move); ``q_init`` warm
        starts the IK joints (default: their values in ``qpos``); ``q_nominal`` is the posture to pull toward.
        ``point`` ``[3]`` (site frame) controls a point rigidly attached to the site instead of its origin, e.g. the
        head of a tool held in the hand.
        """
        m, d = self.model, self.scratch
        d.qpos[:] = qpos
        q = (qpos[self.qadr] if q_init is None else np.asarray(q_init, dtype=np.float64)).copy()
        q = np.clip(q, self.lo, self.hi)
        tq = None
        if target_rot is not None:
            tq = np.zeros(4)
            mujoco.mju_mat2Quat(tq, np.asarray(target_rot, dtype=np.float64).reshape(9))
        w_nom = self.nominal_weight if q_nominal is not None else 0.0
        self._point = None if point is None else np.asarray(point, dtype=np.float64).reshape(3)
        n = len(q)
        for _ in range(self.iters):
            d.qpos[self.qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            e = self._error(target_pos, tq)
            if np.linalg.norm(e) < self.tol and w_nom == 0.0:
                break
            if self._point is None:
                mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.site)
            else:
                mujoco.mj_jac(m, d, self._jacp, self._jacr, self._controlled_pos(), self.model.site_bodyid[self.site])
            J = self._jacp[:, self.dadr]
            if tq is not None:
                J = np.vstack([J, self.rot_weight * self._jacr[:, self.dadr]])
            active = np.ones(n, dtype=bool)
            for _retry in range(3):
                Ja = J[:, active]
                rhs = Ja.T @ e
                if w_nom:
                    rhs = rhs + w_nom * (q_nominal - q)[active]
                A = Ja.T @ Ja + (self.damping + w_nom) * np.eye(int(active.sum()))
                dq = np.zeros(n)
                dq[active] = np.linalg.solve(A, rhs)
                blocked = active & (((q <= self.lo + 1e-6) & (dq < 0)) | ((q >= self.hi - 1e-6) & (dq > 0)))
                if not blocked.any():
                    break
                active &= ~blocked
            norm = np.abs(dq).max()
            if norm > self.max_step:
                dq *= self.max_step / norm
            q = np.clip(q + dq, self.lo, self.hi)
            if norm < 1e-6:
                break
        return q

    def forward_site(self, qpos: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site position and rotation matrix with the IK joints at ``q`` (others from ``qpos``)."""
        d = self.scratch
        d.qpos[:] = qpos
        d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.site].copy(), d.site_xmat[self.site].reshape(3, 3).copy()
