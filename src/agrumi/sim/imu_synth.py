"""Synthetic IMU measurements from the simulated motion (pure math)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..config import ImuNoise
from ..imu import (
    GRAVITY_M_S2,
    ImuData,
    ImuStream,
    noise_std_discrete,
    random_walk,
    specific_force,
)
from .motion import Motion


@dataclass(frozen=True)
class ImuTruth:
    t_session: np.ndarray  # (N,) session time of each sample
    gyro_bias: np.ndarray  # (N,3) rad/s
    accel_bias: np.ndarray  # (N,3) m/s^2
    rate_hz: float
    time_offset_s: float  # t_imu = t_session + time_offset_s


def imu_kinematics(motion: Motion, t: np.ndarray, T_cam_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """R_S_I (N,3,3), body angular velocity (N,3) rad/s and acceleration of the IMU
    origin in S (N,3) m/s^2, by central differences of the exact pose function
    (steps chosen so truncation and rounding stay far below the sensor noise)."""
    R_C_I, t_C_I = T_cam_imu[:3, :3], T_cam_imu[:3, 3]

    def pose(tt):
        p, R = motion.camera_pose(tt)
        return p + R @ t_C_I, R @ R_C_I

    h_r, h_p = 1e-4, 2e-3
    _, R0 = pose(t)
    _, Rm = pose(t - h_r)
    _, Rp = pose(t + h_r)
    omega = Rotation.from_matrix(np.swapaxes(Rm, 1, 2) @ Rp).as_rotvec() / (2 * h_r)
    # the mid-point rule above gives the rate at t in the frame at t to O(h^2)
    pm, _ = pose(t - h_p)
    p0, _ = pose(t)
    pp, _ = pose(t + h_p)
    accel = (pp - 2 * p0 + pm) / (h_p * h_p)
    return R0, omega, accel


def synthesize_imu(
    rng: np.random.Generator,
    motion: Motion,
    T_imu_cam: np.ndarray,
    noise: ImuNoise,
    nominal_rate: float = 200.0,
) -> tuple[ImuData, ImuTruth]:
    """200 Hz-ish accelerometer and gyroscope in the IMU frame, on the IMU clock.

    The rate is a little off nominal, the clock is offset from the session's by
    tens of ms, the biases start non-zero and random-walk, and white noise
    follows the continuous densities in ``noise``.
    """
    rate = nominal_rate * (1 + rng.uniform(-0.004, 0.004))
    td = rng.uniform(0.015, 0.045) * rng.choice([-1.0, 1.0])
    t0_imu = rng.uniform(0.0, 0.004)
    n = int(np.floor((motion.duration + 0.1 - (t0_imu - td)) * rate))
    t_imu = t0_imu + np.arange(n) / rate
    t_s = t_imu - td
    T_cam_imu = np.linalg.inv(T_imu_cam)
    R_S_I, omega, acc = imu_kinematics(motion, t_s, T_cam_imu)
    g_S = np.array([0.0, 0.0, -GRAVITY_M_S2])
    f = specific_force(R_S_I, acc, g_S)
    dt = 1.0 / rate
    bg = random_walk(rng, n, noise.gyro_random_walk, dt, rng.normal(0, 0.004, 3))
    ba = random_walk(rng, n, noise.accel_random_walk, dt, rng.normal(0, 0.08, 3))
    gyro = omega + bg + rng.normal(0, noise_std_discrete(noise.gyro_noise_density, rate), (n, 3))
    accel = f + ba + rng.normal(0, noise_std_discrete(noise.accel_noise_density, rate), (n, 3))
    data = ImuData(accel=ImuStream(t_imu, accel), gyro=ImuStream(t_imu.copy(), gyro))
    return data, ImuTruth(t_s, bg, ba, rate, td)
