"""IMU data and the IMU measurement model (pure math; no I/O).

Frames and clocks (docs/conventions.md): values are in the IMU frame ``imu``;
``T_imu_cam`` places the on-board camera in it. Sample times are on the IMU
clock, with ``t_imu = t_session + time_offset_s`` (Kalibr's timeshift_cam_imu).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Standard gravity (m/s^2).
GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class ImuStream:
    """One sensor stream: ``t_s`` (N,) seconds and ``values`` (N,3)."""

    t_s: np.ndarray
    values: np.ndarray

    def __post_init__(self) -> None:
        if self.t_s.ndim != 1 or self.values.shape != (len(self.t_s), 3):
            raise ValueError(f"ImuStream: t_s (N,) and values (N,3) expected, got {self.t_s.shape} and {self.values.shape}")

    @property
    def rate_hz(self) -> float:
        """Measured rate: (N - 1) / duration."""
        return (len(self.t_s) - 1) / (self.t_s[-1] - self.t_s[0]) if len(self.t_s) > 1 else float("nan")


@dataclass(frozen=True)
class ImuData:
    """Accelerometer (specific force, m/s^2) and gyroscope (rad/s) on the IMU clock."""

    accel: ImuStream
    gyro: ImuStream


def specific_force(
    R_world_body: np.ndarray,
    accel_world: np.ndarray,
    gravity_world: np.ndarray,
) -> np.ndarray:
    """What an ideal accelerometer reads: ``R^T (a - g)``.

    R_world_body (N,3,3), accel_world (N,3) m/s^2 of the sensor's origin,
    gravity_world (3,) m/s^2 (pointing down). Returns (N,3) in the body frame.
    """
    return np.einsum("nji,nj->ni", R_world_body, accel_world - gravity_world)


def noise_std_discrete(density: float, rate_hz: float) -> float:
    """Per-sample standard deviation of white noise of continuous ``density``."""
    return density * np.sqrt(rate_hz)


def random_walk(rng: np.random.Generator, n: int, density: float, dt: float, start: np.ndarray) -> np.ndarray:
    """(n,3) bias random walk of continuous density ``density`` sampled every ``dt``."""
    steps = rng.normal(0.0, density * np.sqrt(dt), size=(n, 3))
    steps[0] = 0.0
    return start + np.cumsum(steps, axis=0)


#: Camera-to-IMU transform of UMI's GoPro (``IMU.T_b_c1`` of UMI's ORB-SLAM3
#: setting ``gopro10_maxlens_fisheye_setting_v1_720.yaml``, calibrated with
#: OpenImuCameraCalibrator): ``p_imu = T @ p_cam``, for IMU samples in the axis
#: order UMI's ``imu_data.json`` feeds ORB-SLAM3.
UMI_GOPRO_T_IMU_CAM = np.array(
    [
        [0.00156717, -0.99997878, 0.00632289, -0.01321271],
        [-0.99996531, -0.00161881, -0.00817069, -0.00330095],
        [0.00818075, -0.00630987, -0.99994663, -0.05175258],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


# -- GoPro GPMF timing (GoPro's gpmf-parser, GPMF_utils.c GetGPMFSampleRate) ---------------
def gpmf_linear_timing(counts: np.ndarray, payload_end_s: np.ndarray) -> tuple[float, float]:
    """(time of the first sample, rate) for a stream without STMP (HERO5-7):
    GoPro's precise method, the least-squares line through (payload end time,
    samples so far), the first sample where that line crosses zero."""
    y = np.cumsum(counts).astype(float)
    x = np.asarray(payload_end_s, float)
    mx, my = x.mean(), y.mean()
    rate = float(np.sum((x - mx) * (y - my)) / np.sum((x - mx) ** 2))
    intercept = my - rate * mx
    return -intercept / rate, rate


def gpmf_stmp_times(counts: np.ndarray, stmp_s: np.ndarray) -> np.ndarray:
    """Sample times from each payload's STMP (the time of its first sample),
    the samples spread evenly up to the next payload's STMP; the last payload
    at the mean rate of the others (HERO8 and later, MAX)."""
    counts = np.asarray(counts, int)
    stmp_s = np.asarray(stmp_s, float)
    if len(counts) > 1:
        rate_last = float(np.sum(counts[:-1]) / (stmp_s[-1] - stmp_s[0]))
    else:
        raise ValueError("gpmf_stmp_times: at least two payloads are needed")
    ends = np.append(stmp_s[1:], stmp_s[-1] + counts[-1] / rate_last)
    return np.concatenate([s + (e - s) * np.arange(n) / n for s, e, n in zip(stmp_s, ends, counts)])
