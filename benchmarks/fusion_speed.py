"""Time of the fusion on a long synthetic session, on one core.

The issue's target: fuse and smooth a 10-minute session (200 Hz IMU, two
external cameras at 30 Hz) in at most 3 s on one core, that is 200x real time.
The inputs are built here, pure numpy with a fixed seed, no rendering: a
hand-like camera motion (sums of sinusoids, with fast twists), the IMU it
implies in the frame of UMI's GoPro IMU in a world tilted 30 deg from level,
with white noise and random-walk biases at the default densities, and each
camera's poses with 1 mm / 0.1 deg noise and the matching covariance. Each
method is timed (median of --repeat) with the queries at the on-board frames
(60 Hz, what ``agrumi track`` asks for) and at the pose timestamps; the errors
against the synthetic truth show that the run is not a broken one. An
untimed warm-up call per method loads numba's compiled kernels first (they
compile once per install); its time is printed, and with ``--cold`` (an
empty numba cache) it is the compile time. User and system CPU time show
where the wall time goes.

    python benchmarks/fusion_speed.py [--minutes 10] [--repeat 3]
"""

import os
import sys
import tempfile

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"  # before numpy is imported
if "--cold" in sys.argv:  # an empty numba cache: the warm-up call compiles the kernels
    os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="agrumi-numba-")

import argparse
import resource
import statistics
import time

import numpy as np
from scipy.spatial.transform import Rotation

from agrumi import fusion
from agrumi.config import ImuNoise
from agrumi.fusion_rl import fuse_rl
from agrumi.imu import (
    GRAVITY_M_S2,
    UMI_GOPRO_T_IMU_CAM,
    noise_std_discrete,
    random_walk,
    specific_force,
)

IMU_HZ, CAM_HZ, FRAME_HZ = 200.0, 30.0, 60.0
POS_STD, ROT_STD = 1e-3, np.radians(0.1)
# (amplitude, frequency Hz, phase) per axis: slow wide sweeps, smaller faster shakes
POS_TERMS = [[(0.3, 0.05, 0.0), (0.05, 0.4, 1.0), (0.01, 1.7, 2.0)],
             [(0.25, 0.07, 1.0), (0.04, 0.55, 0.3), (0.008, 2.1, 1.1)],
             [(0.2, 0.03, 2.0), (0.06, 0.3, 2.5), (0.01, 1.3, 0.7)]]
ROT_TERMS = [[(0.5, 0.04, 0.0), (0.15, 0.35, 1.2)],
             [(0.4, 0.06, 2.0), (0.1, 0.5, 0.1)],
             [(0.6, 0.025, 1.0), (0.1, 0.45, 2.2)]]


def _sines(terms, t: np.ndarray, order: int = 0) -> np.ndarray:
    """Sum of sinusoids per axis, or its ``order``-th derivative (0 or 2), (N,3)."""
    out = np.zeros((len(t), 3))
    for axis, tt in enumerate(terms):
        for a, f, ph in tt:
            w = 2 * np.pi * f
            out[:, axis] += a * (-w * w) ** (order // 2) * np.sin(w * t + ph)
    return out


def camera_pose(t: np.ndarray, order: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Camera position (or its acceleration, order=2) and rotation (N,3,3) in the world.
    A twist of up to 0.8 rad at 1.5 Hz about the optical axis every 20 s."""
    phi = _sines(ROT_TERMS, t)
    twist = 0.8 * np.sin(2 * np.pi * 1.5 * t) * np.clip(np.sin(2 * np.pi * t / 20), 0, None) ** 8
    R = Rotation.from_rotvec(phi).as_matrix() @ Rotation.from_rotvec(twist[:, None] * [0, 0, 1.0]).as_matrix()
    return _sines(POS_TERMS, t, order), R


def synthesize(minutes: float, seed: int = 0):
    """IMU samples, pose measurements, noise model and duration (s) of a session."""
    rng, T, noise = np.random.default_rng(seed), minutes * 60.0, ImuNoise()
    T_cam_imu = np.linalg.inv(UMI_GOPRO_T_IMU_CAM)
    R_ci, t_ci = T_cam_imu[:3, :3], T_cam_imu[:3, 3]
    # the IMU's rate and its origin's acceleration: the camera's (exact) plus the lever
    # arm's, both by central differences of the rotation with h = 0.1 ms
    t, h = np.arange(-0.05, T + 0.05, 1 / IMU_HZ), 1e-4
    (_, Rm), (acc_c, Rc), (_, Rp) = camera_pose(t - h), camera_pose(t, order=2), camera_pose(t + h)
    omega = Rotation.from_matrix(np.swapaxes(Rm @ R_ci, 1, 2) @ (Rp @ R_ci)).as_rotvec() / (2 * h)
    lever = (Rp + Rm - 2 * Rc) @ t_ci / (h * h)
    g = Rotation.from_euler("x", 30, degrees=True).apply([0.0, 0.0, -GRAVITY_M_S2])  # a tilted world
    n = len(t)  # biases random-walk from a random start, as the simulator's
    bg = random_walk(rng, n, noise.gyro_random_walk, 1 / IMU_HZ, rng.normal(0, 0.004, 3))
    ba = random_walk(rng, n, noise.accel_random_walk, 1 / IMU_HZ, rng.normal(0, 0.08, 3))
    gyro = omega + bg + rng.normal(0, noise_std_discrete(noise.gyro_noise_density, IMU_HZ), (n, 3))
    accel = specific_force(Rc @ R_ci, acc_c + lever, g) + ba \
        + rng.normal(0, noise_std_discrete(noise.accel_noise_density, IMU_HZ), (n, 3))
    imu = fusion.ImuSamples(t, gyro, accel)
    # two cameras at 30 Hz, the second a third of a frame later
    t0 = np.arange(0, T, 1 / CAM_HZ)
    tm, src = np.concatenate([t0, t0 + 1 / (3 * CAM_HZ)]), np.repeat([0, 1], len(t0))
    o = np.argsort(tm, kind="stable")
    tm, src = tm[o], src[o]  # sorted by time
    p, R = camera_pose(tm)
    p += rng.normal(0, POS_STD, p.shape)
    R = Rotation.from_rotvec(rng.normal(0, ROT_STD, p.shape)).as_matrix() @ R
    cov = np.tile(np.diag([POS_STD ** 2] * 3 + [ROT_STD ** 2] * 3), (len(tm), 1, 1))
    return imu, fusion.PoseMeasurements(tm, p, R, cov, src), fusion.NoiseModel(**noise.model_dump()), T


def _poses(fuse_fn, **kw):
    """The camera poses (p, R) of a fusion function returning a FusedTrajectory."""
    def f(imu, meas, tq, T, nm):
        r = fuse_fn(imu, meas, tq, T, nm, **kw)
        return r.p, r.R
    return f


def methods() -> dict:
    """name -> f(imu, meas, t_query, T_imu_cam, noise) -> (p, R) of the camera."""
    table = {"smoother": _poses(fusion.fuse, options=fusion.FusionOptions(smooth=True)),
             "eskf": _poses(fusion.fuse, options=fusion.FusionOptions(smooth=False)),
             "markers": lambda imu, meas, tq, T, nm: fusion.interpolate_markers(meas, tq)[:2]}
    table["rl"] = _poses(fuse_rl)
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--methods", nargs="*", help="a subset of the methods (default all)")
    ap.add_argument("--cold", action="store_true", help="start from an empty numba cache, so the warm-up time is the compile time")
    a = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    imu, meas, nm, T = synthesize(a.minutes)
    print(f"# fusion speed: {a.minutes:g} min, {len(imu.t)} IMU samples, {len(meas.t)} poses from 2 cameras, "
          f"one core, median of {a.repeat}\n")
    table = methods()
    for label, tq in ((f"on-board frames ({FRAME_HZ:g} Hz)", np.arange(0, T, 1 / FRAME_HZ)), ("pose timestamps", meas.t)):
        p_true, R_true = camera_pose(tq)
        print(f"## queries at the {label}: {len(tq)}\n")
        print("| method | time (s) | x real time | user CPU (s) | system (s) | position RMSE (mm) | rotation RMSE (deg) "
              "| warm-up call (s) |")
        print("|---|---|---|---|---|---|---|---|")
        for name in a.methods or table:
            t0 = time.perf_counter()
            table[name](imu, meas, tq[:100], UMI_GOPRO_T_IMU_CAM, nm)  # warm-up: numba's kernels load (or compile) here
            warm = time.perf_counter() - t0
            times, user, system = [], [], []
            for _ in range(a.repeat):
                r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
                p, R = table[name](imu, meas, tq, UMI_GOPRO_T_IMU_CAM, nm)
                times.append(time.perf_counter() - t0)
                r1 = resource.getrusage(resource.RUSAGE_SELF)
                user.append(r1.ru_utime - r0.ru_utime)
                system.append(r1.ru_stime - r0.ru_stime)
            s = statistics.median(times)
            ep = np.linalg.norm(p - p_true, axis=1)
            er = np.degrees(Rotation.from_matrix(R @ np.swapaxes(R_true, 1, 2)).magnitude())
            print(f"| {name} | {s:.2f} | {T / s:.0f} | {statistics.median(user):.2f} | {statistics.median(system):.2f} | "
                  f"{np.sqrt(np.mean(ep ** 2)) * 1e3:.2f} | {np.sqrt(np.mean(er ** 2)):.3f} | {warm:.1f} |", flush=True)
        print()


if __name__ == "__main__":
    main()
