"""Scripted expert controllers: good demonstrations for datasets, from the simulator's privileged state.

Each expert reads `env.expert_state()` (named simulator quantities, never the images) and returns an
action in [-1, 1]. They are deterministic functions of the state (the lift expert also keeps its
phase), so an episode stays a pure function of its seed; `policies.make_policy` adds action noise.

- reacher: inverse kinematics of the 2-link arm to the target, then PD control on the joint angles.
- pendulum: energy pumping up to the upright energy, then a PD balance near the top.
- lift: line up above the cube, descend, close the gripper, lift; start over if the cube slips out.
"""

from __future__ import annotations

import numpy as np

# --- reacher (dm_control reacher.xml) -------------------------------------------------------------
_ARM, _HAND = 0.12, 0.12  # shoulder->wrist and wrist->finger lengths (body offsets in reacher.xml)
_WRIST_LIMIT = np.deg2rad(160.0)


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


def reacher_finger(angles) -> np.ndarray:
    """The fingertip's (x, y) from the joint angles (..., 2) (shoulder, wrist): the arm's forward
    kinematics, the shoulder at the origin. The target is finger + `to_target` of the state."""
    q = np.asarray(angles, np.float64)
    outer = q[..., 0] + q[..., 1]
    return np.stack(
        [_ARM * np.cos(q[..., 0]) + _HAND * np.cos(outer), _ARM * np.sin(q[..., 0]) + _HAND * np.sin(outer)], -1
    )


class _FeedbackExpert:
    """An expert that is a pure function of the simulator's state: nothing to reset per episode."""

    def __init__(self, env):
        self.env = env

    def reset(self, seed: int) -> None:
        pass


class ReacherExpert(_FeedbackExpert):
    """IK to the target, PD on the joint angles (torque = gear .05 x action, so gains are in action units)."""

    kp, kd = 4.0, 0.25

    def act(self, observation) -> np.ndarray:
        s = self.env.expert_state()
        q, qdot = s["position"], s["velocity"]
        target = reacher_finger(q) + s["to_target"]  # the shoulder is at the origin
        reach = np.clip(np.linalg.norm(target), 1e-3, _ARM + _HAND - 1e-3)
        cos_elbow = (reach**2 - _ARM**2 - _HAND**2) / (2 * _ARM * _HAND)
        elbow = np.arccos(np.clip(cos_elbow, np.cos(_WRIST_LIMIT), 1.0))
        elbow = elbow if q[1] >= 0 else -elbow  # keep the elbow on its side: no flip through straight
        shoulder = np.arctan2(target[1], target[0]) - np.arctan2(_HAND * np.sin(elbow), _ARM + _HAND * np.cos(elbow))
        error = np.array([_wrap(shoulder - q[0]), elbow - q[1]])
        return np.clip(self.kp * error - self.kd * qdot, -1, 1).astype(np.float32)


# --- pendulum (dm_control pendulum.xml) -----------------------------------------------------------
_MASS, _LENGTH, _G = 1.0, 0.5, 9.81  # the bob; pole and base are massless
_INERTIA = _MASS * _LENGTH**2 + 0.4 * _MASS * 0.05**2  # point mass + the 5 cm sphere


class PendulumExpert(_FeedbackExpert):
    """Energy-based swing-up, PD balance once near the top.

    orientation = (zz, xz) of the pole frame = (cos, sin) of the hinge angle from upright; the torque
    (1 N m at most) is ~5x too weak to lift the 0.5 m, 1 kg bob directly, so energy is pumped in by
    pushing along the velocity until the pendulum's energy reaches the upright energy.
    """

    balance_cos = np.cos(np.deg2rad(30))  # inside this cone: balance, outside: pump
    kp, kd, k_energy = 10.0, 1.0, 5.0  # k_energy: saturates until 0.2 J short (damping eats the rest)

    def act(self, observation) -> np.ndarray:
        s = self.env.expert_state()
        cos, sin = s["orientation"]
        omega = s["velocity"][0]
        angle = np.arctan2(sin, cos)  # 0 = upright
        if cos > self.balance_cos:
            torque = -self.kp * angle - self.kd * omega
        else:
            energy = 0.5 * _INERTIA * omega**2 + _MASS * _G * _LENGTH * cos
            shortfall = _MASS * _G * _LENGTH - energy  # > 0: push along the motion; < 0: brake
            direction = np.sign(omega) if abs(omega) > 1e-3 else 1.0  # at rest: start a swing
            torque = self.k_energy * shortfall * direction
        return np.clip([torque], -1, 1).astype(np.float32)


# --- lift (robosuite Lift, Panda, OSC pose deltas: 1 = 5 cm or 0.5 rad per step) ------------------
def _rotation_error(goal: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The rotation taking `current` to `goal` (3x3 world matrices) as sin(angle) * axis: the OSC
    controller applies its rotation deltas on the left, in the robot base frame (= world here)."""
    r = goal @ current.T
    return 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


class LiftExpert:
    """Reach (line up above the cube, then descend) -> close -> lift; back to reach if the cube slips.

    The gripper keeps its start orientation (pointing down): action noise on the rotation dims
    would otherwise tilt it step by step.
    """

    gain = 10.0  # action per metre of position error (saturates beyond 10 cm)
    rot_gain = 1.0  # action per radian of orientation error (= half the error per step)
    hover = 0.06  # approach height above the cube centre while not lined up
    aligned = 0.02  # xy error below which the fingers fit around the cube
    grasp_depth = 0.01  # aim this far below the cube's centre (noise must not leave the fingers on its top)
    grasp_height = 0.01  # close once lined up and the fingers' centre is at most this far above the cube's
    lift_height = 0.15  # above the table: success needs the cube 4 cm up
    close_steps = 8  # the gripper needs ~0.4 s to close on the cube
    slipped = 0.04  # cube this far from the fingers while lifting: dropped

    def __init__(self, env):
        self.env = env
        self.reset(0)

    def reset(self, seed: int) -> None:
        self.phase, self.closing, self.start_rot = "reach", 0, None

    def act(self, observation) -> np.ndarray:
        s = self.env.expert_state()
        cube, eef = s["cube_pos"], s["eef_pos"]
        if self.start_rot is None:
            self.start_rot = s["eef_rot"]
        offset = cube - eef
        if self.phase == "lift" and np.linalg.norm(offset) > self.slipped:
            self.phase = "reach"
        if self.phase == "reach" and np.linalg.norm(offset[:2]) < self.aligned and offset[2] > -self.grasp_height:
            self.phase, self.closing = "close", 0
        if self.phase == "close":
            self.closing += 1
            if self.closing > self.close_steps:
                self.phase = "lift"

        if self.phase == "reach":
            # lower as the fingers line up (smoothly, so noise jitters the height instead of toggling it)
            misaligned = np.clip(np.linalg.norm(offset[:2]) / self.aligned - 0.5, 0.0, 1.0)
            target, grip = cube + [0, 0, misaligned * self.hover - self.grasp_depth], -1.0  # open
        elif self.phase == "close":
            target, grip = cube - [0, 0, self.grasp_depth], 1.0
        else:
            target, grip = np.array([cube[0], cube[1], s["table_z"][0] + self.lift_height]), 1.0
        action = np.zeros(7)
        action[:3] = self.gain * (target - eef)
        action[3:6] = self.rot_gain * _rotation_error(self.start_rot, s["eef_rot"])
        action[6] = grip
        return np.clip(action, -1, 1).astype(np.float32)


EXPERTS = {"reacher": ReacherExpert, "pendulum": PendulumExpert, "lift": LiftExpert}  # by TaskSpec.domain
