"""Door expert: hook the lever, turn the latch, pull the door ajar, go round it and push it open (privileged state).

The palm (``S_grasp``) is placed by damped-least-squares IK (position + orientation) over the forearm slide, the
three arm rotations and the two wrist joints. Grasp targets are a fixed palm pose in the *latch* frame, evaluated on
a scratch copy of the kinematics at a chosen latch and door angle, so turning the lever and following the door's
circle are one computation with different joint values; later targets are points in the *door* frame.

Phases (step budgets in :data:`STEPS`, with state checks):

1. approach 10 cm above the lever, fingers hooked (knuckles ~90 deg); descend so they hang between lever and door;
2. wrap the fingers (PIP/DIP ~1.6) and turn the grasp about the latch axis (target 1.9 rad: the latch lags the
   hand; it must pass ~1.2 rad or the bolt jams the door at ~0.14 rad);
3. pull: the target follows the door's circle at its measured angle plus a lead, with orientation weighted down
   (the wrist cannot also follow the door's yaw); the lead drops near the end so the door is not flung into the
   hand and kicked back shut; ends when the door stops (holding the lever the arm reaches only ~1.05-1.2 rad);
4. let go: straighten the fingers, back off the lever, move beyond the door's free edge, round it to behind the
   door, slide along its back face (the palm keeps its release orientation relative to the door), then press a
   fixed depth into the back face (with the back of the hand) at the door's current angle -- a steady push that
   follows the door until it hits its stop.

Success: door hinge >= 1.35 rad at the last of 200 steps. Measured (tuned on raw gymnasium seeds 0-49): 300/300
on raw seeds 0-299, 50/50 on env seeds from 1000 through ``recipes/eval_expert.py``; first success ~163 steps.
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from envs.experts.adroit.hand import HandPoser
from envs.experts.base import Controller
from envs.experts.control import DlsIk, name_ids, site_pose

ARM = ("ARTz", "ARRx", "ARRy", "ARRz", "WRJ1", "WRJ0")
# (kp, kd): the slide is stiff and damped; rotations rely on the model's joint damping (20) -- extra damping held
# over a 10 ms step destabilises the light forearm; the wrist is light, so lightly damped.
GAINS = {"ARTz": (2000, 120), "ARRx": (500, 0), "ARRy": (500, 0), "ARRz": (500, 0), "WRJ1": (30, 0.3),
         "WRJ0": (30, 0.3)}
#: IK iterations per step (warm started from the previous step's solution, so a few suffice).
IK_ITERS = 8
#: Step counts of the phases (``settle``: extra steps on the lever before wrapping; ``stall``: steps without door
#: progress that end the pull).
STEPS = {"approach": 20, "descend": 10, "settle": 3, "wrap": 8, "turn": 15, "stall": 5, "back_off": 10, "side": 10,
         "behind": 12, "slide": 15}


class DoorExpert(Controller):
    """Scripted door expert for ``AdroitHandDoor-v1``. ``extras()['q_des']`` is the desired joints ``[28]``.

    Geometry arguments are metres in the latch frame (``grasp_offset``: palm from the handle site when grasped) or
    the door frame (x toward the hinge, y out of the back face; the panel is 0.1 m thick, its free edge at
    x = -0.25): ``backoff`` (pull away from the lever after letting go), ``clear_x`` (beyond the free edge),
    ``back`` (palm site to the back of the hand), ``push_gap``/``slide_gap`` (clearance behind the back face while
    going round / sliding), ``push_x`` and ``push_depth`` (where and how deep the push target sits in the door).
    ``turn_with_door``: while going round, the palm orientation turns with the door if it moved since the release
    (else it stays fixed in the world). ``steps`` overrides entries of :data:`STEPS`.
    """

    extra_specs: ClassVar[dict[str, tuple[int, ...]]] = {"q_des": (28,)}

    def __init__(
        self,
        model: Any,
        grasp_offset=(0.0, 0.015, 0.02),
        above: float = 0.1,
        turn_angle: float = 1.9,
        unlatched: float = 1.45,
        pull_lead: float = 0.25,
        slow_at: float = 0.75,
        slow_lead: float = 0.08,
        release_angle: float = 0.9,
        pull_rot_weight: float = 0.1,
        finger_kp: float = 5.0,
        backoff: float = 0.1,
        clear_x: float = -0.45,
        back: float = 0.04,
        push_gap: float = 0.06,
        push_x: float = -0.1,
        slide_gap: float = 0.08,
        push_depth: float = 0.08,
        reach_tol: float = 0.07,
        backoff_tol: float = 0.03,
        steps: dict | None = None,
        turn_with_door: bool = True,
    ):
        if model.nu != 28:
            raise ValueError(f"DoorExpert drives AdroitHandDoor (28 actuators); this model has {model.nu}")
        self.model = model
        self.hand = HandPoser(model, GAINS, finger_kp=finger_kp)
        self.ik = DlsIk(model, "S_grasp", ARM, rot_weight=0.3, nominal_weight=1e-3, iters=IK_ITERS)
        # While pulling, the palm cannot also follow the door's yaw (the wrist runs into its limit near 0.4 rad):
        # orientation is weighted down so that the hand keeps its hold on the lever's position.
        self.ik_pull = DlsIk(model, "S_grasp", ARM, rot_weight=pull_rot_weight, nominal_weight=1e-3, iters=IK_ITERS)
        self.kin = mujoco.MjData(model)
        self.latch_body, self.door_body = (int(i) for i in name_ids(model, mujoco.mjtObj.mjOBJ_BODY, ["latch", "door"]))
        jd, jl = name_ids(model, mujoco.mjtObj.mjOBJ_JOINT, ["door_hinge", "latch"])
        self.door_adr, self.latch_adr = int(model.jnt_qposadr[jd]), int(model.jnt_qposadr[jl])
        self.door_dof = int(model.jnt_dofadr[jd])
        self.grasp = np.asarray(grasp_offset, dtype=float)
        self.above, self.turn_angle, self.unlatched = above, turn_angle, unlatched
        self.pull_lead, self.slow_at, self.slow_lead = pull_lead, slow_at, slow_lead
        self.release_angle, self.backoff, self.clear_x = release_angle, backoff, clear_x
        self.back, self.push_gap, self.push_x = back, push_gap, push_x
        self.slide_gap, self.push_depth = slide_gap, push_depth
        self.reach_tol, self.backoff_tol = reach_tol, backoff_tol
        self.turn_with_door = bool(turn_with_door)
        self.steps = dict(STEPS)
        if steps:
            unknown = sorted(set(steps) - set(STEPS))
            if unknown:
                raise KeyError(f"unknown phase step counts {unknown}; valid: {sorted(STEPS)}")
            self.steps.update(steps)
        self.hooked = self.hand.fingers_q(FFJ2=1.5, MFJ2=1.5, RFJ2=1.5, LFJ2=1.5, THJ4=0.3)
        wrap = {}
        for f in ("FF", "MF", "RF", "LF"):
            wrap.update({f + "J2": 1.5, f + "J1": 1.6, f + "J0": 1.6})
        self.wrapped = self.hand.fingers_q(**wrap, THJ4=0.3)
        self.flat = self.hand.fingers_q()

    # -- kinematics of the door/latch at chosen joint values ----------------------------------------------------
    def latch_frame(self, qpos: np.ndarray, door: float, latch: float) -> tuple[np.ndarray, np.ndarray]:
        """World position ``[3]`` and rotation ``[3, 3]`` of the latch body with the door/latch joints set."""
        k = self.kin
        k.qpos[:] = qpos
        k.qpos[self.door_adr], k.qpos[self.latch_adr] = door, latch
        mujoco.mj_kinematics(self.model, k)
        return k.xpos[self.latch_body].copy(), k.xmat[self.latch_body].reshape(3, 3).copy()

    def palm_target(self, qpos, door, latch, offset) -> tuple[np.ndarray, np.ndarray]:
        """Palm pose for a latch-frame ``offset`` ``[3]`` (from the handle), palm orientation fixed in that frame."""
        pos, rot = self.latch_frame(qpos, door, latch)
        return pos + rot @ (self.handle_l + offset), rot @ self.palm_rot_l

    def _door_point(self, qpos, door: float, local, z: float | None = None) -> np.ndarray:
        """World point of a door-frame ``local`` ``[3]`` with the hinge at ``door`` (optionally at world height ``z``)."""
        k = self.kin
        k.qpos[:] = qpos
        k.qpos[self.door_adr] = door
        mujoco.mj_kinematics(self.model, k)
        p = k.xpos[self.door_body] + k.xmat[self.door_body].reshape(3, 3) @ np.asarray(local, dtype=float)
        if z is not None:
            p[2] = z
        return p

    def _door_rot(self, qpos, door: float) -> np.ndarray:
        """World rotation ``[3, 3]`` of the door frame with the hinge at ``door``."""
        k = self.kin
        k.qpos[:] = qpos
        k.qpos[self.door_adr] = door
        mujoco.mj_kinematics(self.model, k)
        return k.xmat[self.door_body].reshape(3, 3).copy()

    def _door_local(self, qpos, door: float, world: np.ndarray) -> np.ndarray:
        """Door-frame coordinates ``[3]`` of a world point, with the hinge at ``door``."""
        k = self.kin
        k.qpos[:] = qpos
        k.qpos[self.door_adr] = door
        mujoco.mj_kinematics(self.model, k)
        return k.xmat[self.door_body].reshape(3, 3).T @ (world - k.xpos[self.door_body])

    def reset(self, sim: Any, seed: int) -> None:
        m, d = sim.model, sim.data
        self.t = 0
        self.phase, self.phase_t = "approach", 0
        lpos, lrot = self.latch_frame(d.qpos, 0.0, 0.0)
        handle, _ = site_pose(m, d, "S_handle")
        _, palm_rot = site_pose(m, d, "S_grasp")
        self.handle_l = lrot.T @ (handle - lpos)
        self.palm_rot_l = lrot.T @ palm_rot
        self.q_nom = d.qpos[self.ik.qadr].copy()
        self.q_arm = self.q_nom.copy()
        self.q_des = np.zeros(m.nu)
        self.best_door, self.stall = 0.0, 0
        self.phase_starts = {"approach": 0}  # phase -> first step (diagnostics)

    def _next(self, phase: str) -> None:
        self.phase, self.phase_t = phase, 0

    def act(self, sim: Any) -> np.ndarray:
        m, d = sim.model, sim.data
        door, latch = float(d.qpos[self.door_adr]), float(d.qpos[self.latch_adr])
        p, k = self.phase, self.phase_t
        n = self.steps
        fingers = self.flat
        rot = None
        if p == "approach":  # above the lever, fingers hooked
            fingers = self.hooked
            pos, rot = self.palm_target(d.qpos, 0.0, 0.0, self.grasp + [0.0, 0.0, self.above])
            if k + 1 >= n["approach"]:
                self._next("descend")
        elif p == "descend":  # palm onto the lever, hooked fingers between lever and door
            fingers = self.hooked
            frac = min(1.0, (k + 1) / n["descend"])
            pos, rot = self.palm_target(d.qpos, 0.0, 0.0, self.grasp + [0.0, 0.0, self.above * (1 - frac)])
            if k + 1 >= n["descend"] + n["settle"]:
                self._next("wrap")
        elif p == "wrap":  # curl the fingers round the lever
            fingers = self.hooked + (self.wrapped - self.hooked) * min(1.0, (k + 1) / n["wrap"])
            pos, rot = self.palm_target(d.qpos, 0.0, 0.0, self.grasp)
            if k + 1 >= n["wrap"] + 2:
                self._next("turn")
        elif p == "turn":  # turn the grasp about the latch axis (the target overshoots the latch, which lags)
            fingers = self.wrapped
            th = self.turn_angle * min(1.0, (k + 1) / n["turn"])
            pos, rot = self.palm_target(d.qpos, 0.0, th, self.grasp)
            if k + 1 >= n["turn"] and (latch > self.unlatched or k + 1 >= n["turn"] + 15):
                self._next("pull")
        elif p == "pull":  # follow the door's circle ahead of its angle; gently near the end (no kick back)
            fingers = self.wrapped
            lead = self.pull_lead if door < self.slow_at else self.slow_lead
            pos, rot = self.palm_target(d.qpos, door + lead, self.turn_angle, self.grasp)
            if door > self.best_door + 0.005:
                self.best_door, self.stall = door, 0
            else:
                self.stall += 1
            moving = abs(float(d.qvel[self.door_dof])) > 0.5
            if (door >= self.release_angle and not moving) or self.stall > n["stall"]:
                self._next("back_off")
                palm, self.rel_rot = site_pose(m, d, "S_grasp")
                self.rel_rot_door = self._door_rot(d.qpos, door).T @ self.rel_rot
                self.rel_z = palm[2]
                self.last_pos = self._door_local(d.qpos, door, palm)  # waypoints below are door-frame points
        else:
            # Let go and go round the door's free edge to its back face, then push it open. Waypoints are door-frame
            # points (x toward the hinge, y out of the back face) at the door's current angle, at the palm height of
            # the release; the palm keeps its release orientation. A waypoint is done once the palm is within
            # ``reach_tol`` of it (or after its step budget); the servo smooths the jumps between them.
            rot = self.rel_rot
            if self.turn_with_door and p != "push":  # keep the fingers parallel to the door if it moved
                rot = self._door_rot(d.qpos, door) @ self.rel_rot_door
            palm = self._door_local(d.qpos, door, site_pose(m, d, "S_grasp")[0])
            if p == "back_off" and k == 0:
                self.release_local = self.last_pos.copy()
            face = 0.05 + self.back
            rel = self.release_local
            goals = {"back_off": [rel[0], rel[1] - self.backoff, 0.0],
                     "side": [self.clear_x, rel[1] - self.backoff, 0.0],
                     "behind": [self.clear_x, face + self.push_gap, 0.0],
                     "slide": [self.push_x, face + self.slide_gap, 0.0]}
            if p == "push":  # press ``push_depth`` into the back face: a steady push that follows the door
                local = np.array([self.push_x, face - self.push_depth, 0.0])
            else:
                local = np.asarray(goals[p], dtype=float)
                tol = self.backoff_tol if p == "back_off" else self.reach_tol  # clear the lever before moving on
                if np.linalg.norm((palm - local)[:2]) < tol or k + 1 >= n[p]:
                    self._next({"back_off": "side", "side": "behind", "behind": "slide", "slide": "push"}[p])
            pos = self._door_point(d.qpos, door, local, z=self.rel_z)
        ik = self.ik_pull if p == "pull" else self.ik
        self.q_arm = ik.solve(d.qpos, pos, rot, q_init=self.q_arm, q_nominal=self.q_nom)
        action, self.q_des = self.hand.action(d, self.q_arm, fingers)
        self.t += 1
        if self.phase != p:
            self.phase_starts[self.phase] = self.t
        self.phase_t = 0 if self.phase != p else self.phase_t + 1
        return action

    def extras(self) -> dict[str, np.ndarray]:
        return {"q_des": self.q_des.astype(np.float32)}
