"""Hammer expert: fixed joint-space grasp, lift, then a planned strike on the nail (privileged state).

The hammer always starts at the same pose (only the nail board's height is randomised), so one joint-space grasp
serves every episode: pitch the arm to its lowest limit with the wrist flexed, close the fingers with a stiff
finger gain (so they squeeze the handle rather than just reach a posture), lift. Pushing the nail moves it only
1-2 cm, so it is struck: once the hammer is held, the head point (``tool`` site) is measured in the palm frame, a
"hit" pose puts it on the nail head by IK (arm pitch/yaw and wrist deviation), a "back-swing" pose adds yaw and
wrist deviation away from the nail, and the strike commands ``hit + overshoot * (hit - backswing)`` for a few
steps before holding the hit pose. Success: nail head within 1 cm of its goal (>= 8.1 cm of travel).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.experts.adroit.hand import HandPoser
from envs.experts.base import Controller
from envs.experts.control import DlsIk, site_pose

ARM = ("ARRx", "ARRy", "WRJ1", "WRJ0")
# Rotations lean on the model's joint damping (20); the wrist is light, so lightly damped.
GAINS = {"ARRx": (500, 0), "ARRy": (500, 0), "WRJ1": (30, 0.3), "WRJ0": (30, 0.3)}


class HammerExpert(Controller):
    """Scripted hammer expert for ``AdroitHandHammer-v1``. ``extras()['q_des']`` is the desired joints ``[26]``."""

    extra_specs = {"q_des": (26,)}

    def __init__(
        self,
        model: Any,
        backswing_yaw: float = 0.1,
        backswing_wrist: float = 0.6,
        overshoot: float = 1.0,
        strike_steps: int = 10,
        windup_steps: int = 20,
        settle_steps: int = 5,
        raise_pitch: float = 0.15,
        max_strikes: int = 1,
        min_aim_z: float = 0.125,
        finger_kp: float = 5.0,
        aim_x: float = 0.02,
        aim_y: float = 0.06,
        aim_z: float = 0.0,
    ):
        self.hand = HandPoser(model, GAINS, finger_kp=finger_kp)
        self.ik = DlsIk(model, "S_grasp", ARM, rot_weight=0.0, iters=60, max_step=0.1)
        self.back = np.array([0.0, backswing_yaw, backswing_wrist, 0.0])
        self.aim = np.array([aim_x, aim_y, aim_z])
        self.overshoot, self.strike_steps = overshoot, int(strike_steps)
        self.raise_pitch, self.max_strikes, self.min_aim_z = raise_pitch, int(max_strikes), min_aim_z
        self.windup, self.settle, self.done_tol = int(windup_steps), int(settle_steps), 0.005
        self.cycle = self.windup + self.strike_steps + self.settle
        # Pre-grasp arm posture: lowest pitch, wrist flexed, slight yaw; closed grip with the thumb opposed.
        self.pre = np.array([0.25, 0.1, 0.14, -0.1])
        self.lifted = np.array([-0.25, 0.1, 0.14, -0.1])
        self.open = self.hand.fingers_q()
        grip = {}
        for f in ("FF", "MF", "RF", "LF"):
            grip.update({f + "J2": 1.02, f + "J1": 1.52, f + "J0": 0.98})
        self.closed = self.hand.fingers_q(**grip, THJ4=0.91, THJ3=0.65, THJ2=-0.04, THJ1=0.12, THJ0=-0.01)

    def reset(self, sim: Any, seed: int) -> None:
        self.t = 0
        self.hit = self.point = None
        self.striking = True
        self.strikes_done = 0
        self.q_des = np.zeros(sim.model.nu)

    def _plan_strike(self, sim: Any) -> None:
        """Hit/back-swing arm postures ``[4]`` aiming the head point (palm frame) at the nail head as it is now."""
        m, d = sim.model, sim.data
        if self.point is None:  # measured once, while the hammer hangs still in the grip
            palm, rot = site_pose(m, d, "S_grasp")
            tool, _ = site_pose(m, d, "tool")
            self.point = rot.T @ (tool - palm)
        nail, _ = site_pose(m, d, "S_target")
        q = d.qpos[self.hand.servo.qadr[self.hand.arm]].copy() if self.hit is None else self.hit
        target = nail + self.aim
        target[2] = max(target[2], self.min_aim_z)  # low boards: strike the upper part of the nail head
        self.hit = self.ik.solve(d.qpos, target, q_init=q, point=self.point)
        self.backswing = np.clip(self.hit + self.back, self.ik.lo, self.ik.hi)

    def _nail_done(self, sim: Any) -> bool:
        m, d = sim.model, sim.data
        nail, _ = site_pose(m, d, "S_target")
        goal, _ = site_pose(m, d, "nail_goal")
        return bool(np.linalg.norm(nail - goal) < self.done_tol)

    def act(self, sim: Any) -> np.ndarray:
        t = self.t
        fingers = self.closed
        if t < 20:  # reach down around the handle, hand open
            arm, fingers = self.pre, self.open
        elif t < 45:  # squeeze
            arm = self.pre
        elif t < 75:  # lift
            arm = self.pre + (self.lifted - self.pre) * min(1.0, (t - 45) / 25)
        else:
            # Repeated strike cycles (wind up, strike through, settle) until the nail is home, then hold.
            k = (t - 75) % self.cycle
            if k == 0:
                self.striking = self.strikes_done < self.max_strikes and not self._nail_done(sim)
                self.strikes_done += self.striking
                if self.striking:
                    start = self.lifted if self.hit is None else self.hit
                    self._plan_strike(sim)
                    self.wind_from = start
            if not self.striking:
                arm = self.hit
            elif k < self.windup:
                # Lift clear of the nail head first (the head must not hook it and pull it back out), swing back
                # raised, then drop to the back-swing pose.
                up = np.array([-self.raise_pitch, 0.0, 0.0, 0.0])
                third = self.windup // 3
                if k < third:
                    arm = self.wind_from + up * (k + 1) / third
                elif k < 2 * third:
                    arm = self.wind_from + up + (self.backswing - self.wind_from) * (k + 1 - third) / third
                else:
                    arm = self.backswing + up * max(0.0, 1.0 - (k + 1 - 2 * third) / max(1, self.windup - 2 * third - 3))
            elif k < self.windup + self.strike_steps:
                arm = self.hit + self.overshoot * (self.hit - self.backswing)
            else:
                arm = self.hit
        action, self.q_des = self.hand.action(sim.data, arm, fingers)
        self.t += 1
        return action

    def extras(self) -> dict[str, np.ndarray]:
        return {"q_des": self.q_des.astype(np.float32)}
