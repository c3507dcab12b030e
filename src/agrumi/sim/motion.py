"""Human-like harvesting motion with exact derivatives (pure math).

A session is a list of keyframes (time, TCP position, TCP orientation, jaw gap).
Between keyframes every quantity follows a minimum-jerk profile
(10 s^3 - 15 s^4 + 6 s^5), the orientation along the geodesic; a small smooth
hand tremor rides on top. Every phase duration and pose varies with the seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .presets import Preset
from .scene import MAX_WIDTH, TCP_OFFSET, Scene

#: how far from the storage marker (camera centre to marker centre) the gripper
#: counts as having left the storage location in the simulated sessions
LEAVE_DISTANCE = 0.60
#: grasp and release are judged against this width (m): above the largest
#: simulated apple (72 mm) and below the open jaw (~85 mm)
MAX_FRUIT_SIZE = 0.075


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _orient(yaw: float, pitch_down: float, roll: float) -> np.ndarray:
    """R_S_C of a camera looking along +y (at the wall), turned by yaw about the
    scene's z, pitched down about its x axis, rolled about its optical axis."""
    neutral = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: x=X, y=-Z, z=Y
    return (
        Rotation.from_euler("z", yaw).as_matrix()
        @ neutral
        @ Rotation.from_euler("x", -pitch_down).as_matrix()
        @ Rotation.from_euler("z", roll).as_matrix()
    )


@dataclass
class Keyframe:
    t: float
    p: np.ndarray  # TCP position in S
    R: np.ndarray  # R_S_TCP (= R_S_C: the TCP frame is the camera frame shifted)
    width: float
    phase: str


@dataclass
class TaskTruth:
    index: int
    apple: int
    contact_time: float  # the jaw reaches the apple
    open_time: float  # the jaw starts to open over the crate
    twist_peak_rad_s: float
    twist_angle_deg: float


@dataclass
class Motion:
    keys: list[Keyframe]
    tasks: list[TaskTruth]
    duration: float
    tremor: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._t = np.array([k.t for k in self.keys])
        self._p = np.stack([k.p for k in self.keys])
        self._w = np.array([k.width for k in self.keys])
        self._rot = [Rotation.from_matrix(k.R) for k in self.keys]
        self._rel = np.stack([(self._rot[i].inv() * self._rot[i + 1]).as_rotvec() for i in range(len(self.keys) - 1)])
        self._R0 = np.stack([k.R for k in self.keys])

    def _segment(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(np.asarray(t, float), self._t[0], self._t[-1])
        i = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, len(self._t) - 2)
        s = (t - self._t[i]) / (self._t[i + 1] - self._t[i])
        return i, _min_jerk(s)

    def tcp_pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (N,3) and R_S_TCP (N,3,3) at session times t (N,)."""
        t = np.atleast_1d(np.asarray(t, float))
        i, sg = self._segment(t)
        p = self._p[i] + sg[:, None] * (self._p[i + 1] - self._p[i])
        R = self._R0[i] @ Rotation.from_rotvec(sg[:, None] * self._rel[i]).as_matrix()
        dp, dth = self._tremor(t)
        return p + dp, R @ Rotation.from_rotvec(dth).as_matrix()

    def camera_pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """On-board camera centre (N,3) and R_S_C (N,3,3)."""
        p, R = self.tcp_pose(t)
        return p - R @ TCP_OFFSET, R

    def width(self, t: np.ndarray) -> np.ndarray:
        """Jaw gap (N,) in metres (UMI's convention: 0 = closed)."""
        i, sg = self._segment(np.atleast_1d(t))
        return self._w[i] + sg * (self._w[i + 1] - self._w[i])

    def _tremor(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        A_p, A_r, f, ph = self.tremor["A_p"], self.tremor["A_r"], self.tremor["f"], self.tremor["phase"]
        arg = 2 * np.pi * t[:, None, None] * f[None] + ph[None]  # (N, 2, 3)
        s = np.sin(arg)
        return (A_p[None] * s[:, 0]), (A_r[None] * s[:, 1])


#: the range of the detach twists' peak rates over sessions (rad/s)
TWIST_PEAK_RAD_S = (3.0, 9.0)
#: the picker's stance: how far the body turns from facing the wall (rad), which
#: turns the gripper's body markers towards some external cameras and away from others
STANCE_RAD = 0.45


def generate_motion(rng: np.random.Generator, scene: Scene, preset: Preset, lead_s: float = 0.0) -> Motion:
    """The keyframes of ``len(scene.apples)`` harvesting repetitions, after a hold
    of at least ``lead_s`` at the start (for external cameras that start late)."""
    # A session's picker: a tempo from slow to fast (twist peaks of 3-5 rad/s for
    # the slowest, 7-9 for the fastest, every phase 15 % longer or shorter) and
    # a stance, turned away from facing the wall.
    tempo = rng.uniform(0.0, 1.0)
    lo_peak = TWIST_PEAK_RAD_S[0] + tempo * (TWIST_PEAK_RAD_S[1] - TWIST_PEAK_RAD_S[0] - 2.0)
    pace = preset.pace * (1.15 - 0.3 * tempo)
    stance = rng.uniform(-STANCE_RAD, STANCE_RAD)

    def dur(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi) * pace)

    keys: list[Keyframe] = []
    tasks: list[TaskTruth] = []
    open_w = MAX_WIDTH - rng.uniform(0.0, 0.002)

    def add(dt: float, p: np.ndarray, R: np.ndarray, w: float, phase: str) -> None:
        t = keys[-1].t + dt if keys else 0.0
        keys.append(Keyframe(t, np.asarray(p, float), R, float(w), phase))

    R_home = _orient(stance + rng.normal(0, 0.1), rng.uniform(0.1, 0.3), rng.normal(0, 0.05))
    p_home = np.array([-0.30, 0.30, 1.20]) + rng.normal(0, 0.03, 3)
    add(0.0, p_home, R_home, open_w, "start")
    add(max(dur(0.4, 0.7), lead_s), p_home, R_home, open_w, "start")

    for k, apple in enumerate(scene.apples):
        A, r = apple.center, apple.radius
        R_app = _orient(stance + rng.uniform(-0.2, 0.2), rng.uniform(0.0, 0.25), rng.uniform(-0.15, 0.15))
        view = R_app[:, 2]
        # 1. identify the apple from a fixed position, a short dwell
        p_id = A - view * rng.uniform(0.26, 0.34) + rng.normal(0, 0.02, 3)
        add(dur(1.0, 1.4), p_id, R_app, open_w, "to_apple")
        add(dur(0.5, 0.9), p_id, R_app, open_w, "identify")
        # 2. approach: the apple centre between the fingertips
        p_grasp = A - view * 0.004
        add(dur(0.9, 1.3), p_grasp, R_app, open_w, "approach")
        # 3. close on the apple
        add(dur(0.35, 0.6), p_grasp, R_app, 2 * r, "close")
        contact = keys[-1].t
        # 4. twist about the forward axis; min-jerk peak rate is 1.875 angle / T
        angle = np.radians(rng.uniform(60, 120)) * rng.choice([-1.0, 1.0])
        peak = rng.uniform(lo_peak, lo_peak + 2.0)
        T_tw = 1.875 * abs(angle) / peak
        R_tw = R_app @ Rotation.from_euler("z", angle).as_matrix()
        add(T_tw, p_grasp, R_tw, 2 * r, "twist")
        # 5. pull it off the branch
        p_pull = p_grasp - view * rng.uniform(0.12, 0.18) + np.array([0, 0, -0.03])
        add(dur(0.5, 0.8), p_pull, R_tw, 2 * r, "pull")
        # 6. carry it to the crate, pointing down into it, roll undone (whatever
        # the stance: the storage marker must stay where the picker looks)
        R_box = _orient(rng.uniform(-0.12, 0.12), rng.uniform(0.70, 0.87), rng.uniform(-0.12, 0.12))
        p_box = np.array([scene.box_center[0], scene.box_center[1] - 0.02, scene.box_top_z + rng.uniform(0.10, 0.14)])
        p_box[:2] += rng.normal(0, 0.015, 2)
        add(dur(1.3, 1.8), p_box, R_box, 2 * r, "carry")
        # 7. open the gripper
        add(dur(0.1, 0.25), p_box, R_box, 2 * r, "settle")
        opened = keys[-1].t
        add(dur(0.35, 0.55), p_box, R_box, open_w, "open")
        # 8. leave the storage area: up and back towards the trees
        p_leave = p_box + np.array([rng.uniform(-0.45, -0.35), rng.uniform(-0.12, -0.05), rng.uniform(0.30, 0.40)])
        R_leave = _orient(stance + rng.uniform(-0.2, 0.2), rng.uniform(0.3, 0.5), rng.normal(0, 0.05))
        add(dur(0.7, 1.0), p_leave, R_leave, open_w, "leave")
        tasks.append(TaskTruth(k, k, contact, opened, peak, float(np.degrees(angle))))
    add(dur(0.8, 1.1), keys[-1].p, keys[-1].R, open_w, "end")

    tremor = {
        "A_p": rng.uniform(0.0005, 0.0015, (3,)),
        "A_r": rng.uniform(0.001, 0.004, (3,)),
        "f": rng.uniform(1.0, 4.0, (2, 3)),
        "phase": rng.uniform(0, 2 * np.pi, (2, 3)),
    }
    m = Motion(keys, tasks, keys[-1].t, tremor)
    return m


def calibration_motion(rng: np.random.Generator, motion: Motion) -> Motion:
    """UMI's gripper calibration clip: the gripper held still at the session's
    first pose while it opens fully, closes fully and opens again (about 3 s)."""
    k0 = motion.keys[0]
    open_w = k0.width
    keys = []
    t = 0.0
    for dt, w in ((0.0, open_w), (0.5, open_w), (0.7, 0.0), (0.5, 0.0), (0.7, open_w), (0.5, open_w)):
        t += dt * rng.uniform(0.9, 1.1) if dt else 0.0
        keys.append(Keyframe(t, k0.p.copy(), k0.R.copy(), w, "calibration"))
    return Motion(keys, [], keys[-1].t, motion.tremor)
