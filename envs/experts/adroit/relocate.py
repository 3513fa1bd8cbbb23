"""Relocate expert: IK grasp of the ball, lift, carry it onto the target (privileged state).

Phases (step-timed, with position checks): approach 12 cm above the ball -> descend around it -> close a power
grasp -> lift -> carry, placing the palm so that the ball (at the grip offset measured when the grasp closed)
lands on the target. IK runs over all 8 arm joints (3 slides, 3 rotations, 2 wrist) with the palm orientation
held at its initial value, warm started from the last solution and pulled toward the initial posture (the
redundant arm oscillates otherwise).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.experts.adroit.hand import HandPoser
from envs.experts.base import Controller
from envs.experts.control import DlsIk, body_pose, site_pose

ARM = ("ARTx", "ARTy", "ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
# (kp, kd): slides ~20 rad/s, damped; rotations rely on the model's own joint damping (20), since extra damping
# held over a 10 ms step destabilises the light forearm roll (inertia ~0.01); wrist lightly damped.
GAINS = {"ARTx": (2000, 120), "ARTy": (2000, 120), "ARTz": (2000, 120), "ARRx": (500, 0), "ARRy": (500, 0),
         "ARRz": (500, 0), "WRJ1": (30, 0.3), "WRJ0": (30, 0.3)}


class RelocateExpert(Controller):
    """Scripted relocate expert. ``extras()['q_des']`` is the desired joint configuration ``[30]``."""

    extra_specs = {"q_des": (30,)}

    def __init__(self, model: Any, above: float = 0.12, grasp_offset=(0.0, -0.03, -0.005), lift: float = 0.1):
        self.hand = HandPoser(model, GAINS)
        self.ik = DlsIk(model, "S_grasp", ARM, rot_weight=0.5, nominal_weight=1e-3, iters=20)
        self.above, self.grasp, self.lift = above, np.asarray(grasp_offset, dtype=float), lift
        self.open = self.hand.fingers_q(THJ4=0.3, THJ3=0.6)
        self.closed = self.hand.fingers_q(
            FFJ2=1.2, FFJ1=1.3, FFJ0=1.0, MFJ2=1.2, MFJ1=1.3, MFJ0=1.0, RFJ2=1.2, RFJ1=1.3, RFJ0=1.0,
            LFJ2=1.2, LFJ1=1.3, LFJ0=1.0, THJ4=0.6, THJ3=1.1, THJ2=0.2, THJ1=0.4, THJ0=-0.6)

    def reset(self, sim: Any, seed: int) -> None:
        m, d = sim.model, sim.data
        self.t = 0
        _, self.rot = site_pose(m, d, "S_grasp")
        self.q_nom = d.qpos[self.ik.qadr].copy()
        self.q_arm = self.q_nom.copy()
        self.offset = None
        self.q_des = np.zeros(m.nu)

    def act(self, sim: Any) -> np.ndarray:
        m, d = sim.model, sim.data
        ball, _ = body_pose(m, d, "Object")
        target, _ = site_pose(m, d, "target")
        palm, _ = site_pose(m, d, "S_grasp")
        t = self.t
        fingers = self.open
        if t < 35:  # approach above the ball
            goal = ball + self.grasp + [0, 0, self.above]
        elif t < 55:  # descend
            goal = ball + self.grasp
        elif t < 75:  # close the grasp
            goal = ball + self.grasp
            fingers = self.open + (self.closed - self.open) * min(1.0, (t - 55) / 12)
        else:
            if self.offset is None:
                self.offset = palm - ball
            fingers = self.closed
            lift_goal = ball + self.offset
            lift_goal[2] = max(lift_goal[2], 0.035 + self.offset[2] + self.lift)
            goal = lift_goal if t < 95 else target + self.offset
        self.q_arm = self.ik.solve(d.qpos, goal, self.rot, q_init=self.q_arm, q_nominal=self.q_nom)
        action, self.q_des = self.hand.action(d, self.q_arm, fingers)
        self.t += 1
        return action

    def extras(self) -> dict[str, np.ndarray]:
        return {"q_des": self.q_des.astype(np.float32)}
