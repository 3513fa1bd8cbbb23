"""Adroit hand postures and gains shared by the Adroit experts.

The 24-DoF Shadow-style hand has the same joint names in every Adroit task; only the arm in front of it differs.
Finger servos are weak (``force = u - q``), so finger postures are sent as plain position targets, while arm and
wrist joints get stiff, damped, gravity-compensated PD torques (see :class:`envs.experts.control.ServoActions`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from envs.experts.control import ServoActions

__all__ = ["FINGERS", "HandPoser"]

#: Finger joint names in actuator order (wrist joints WRJ1/WRJ0 are part of the "arm" for the experts).
FINGERS = (
    "FFJ3 FFJ2 FFJ1 FFJ0 MFJ3 MFJ2 MFJ1 MFJ0 RFJ3 RFJ2 RFJ1 RFJ0 LFJ4 LFJ3 LFJ2 LFJ1 LFJ0 "
    "THJ4 THJ3 THJ2 THJ1 THJ0"
).split()


class HandPoser:
    """Builds full ``q_des`` vectors ``[nu]`` and turns them into actions for one Adroit model.

    ``arm_gains`` maps an arm/wrist joint name to ``(kp, kd)``; every other actuated joint is a finger, driven
    with stiffness ``finger_kp`` and no extra damping. ``finger_kp = 1`` (default) is the servo's own stiffness,
    i.e. the finger target is sent as a plain position target; grasps that must *squeeze* (a hammer handle, a door
    lever) need ``finger_kp`` of several units, so that a finger blocked short of its target saturates its control.
    """

    def __init__(self, model: mujoco.MjModel, arm_gains: dict[str, tuple[float, float]], finger_kp: float = 1.0):
        self.servo = ServoActions(model)
        names = [model.joint(int(j)).name for j in model.actuator_trnid[:, 0]]
        self.index = {n: i for i, n in enumerate(names)}
        missing = [n for n in arm_gains if n not in self.index]
        if missing:
            raise KeyError(f"arm joints {missing} are not actuated in this model; actuated: {names}")
        if not finger_kp > 0:
            raise ValueError(f"finger_kp must be positive, got {finger_kp}")
        self.kp = np.full(model.nu, float(finger_kp))
        self.kd = np.zeros(model.nu)
        for n, (kp, kd) in arm_gains.items():
            self.kp[self.index[n]], self.kd[self.index[n]] = kp, kd
        self.arm = np.array([self.index[n] for n in arm_gains])
        self.fingers = np.array([self.index[n] for n in FINGERS])

    def fingers_q(self, **joint_values: float) -> np.ndarray:
        """A finger posture ``[22]`` from joint values by name (``FFJ2=1.2``; unspecified joints 0)."""
        q = np.zeros(len(FINGERS))
        for n, v in joint_values.items():
            q[FINGERS.index(n)] = v
        return q

    def action(self, data: mujoco.MjData, q_arm: np.ndarray, q_fingers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(action ``[nu]`` float32, ``q_des`` ``[nu]``) for arm joints ``q_arm`` and finger posture ``q_fingers``."""
        q_des = np.zeros(self.servo.nu)
        q_des[self.arm] = q_arm
        q_des[self.fingers] = q_fingers
        return self.servo.pd_action(data, q_des, self.kp, self.kd, gravity=True), q_des
