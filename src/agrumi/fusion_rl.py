"""robot_localization's EKF, reimplemented to reproduce the paper's method and
to compare against (pure math on arrays).

This follows ``src/ekf.cpp`` and ``src/filter_base.cpp`` of
cra-ros-pkg/robot_localization (the ROS 2 branch) line for line where it
matters, flaws included, because the point is to measure what they cost:

- the 15-dim state [x y z, roll pitch yaw, vx vy vz (body), vroll vpitch vyaw
  (body), ax ay az (body)], Euler angles that are singular at pitch +-90 deg;
- the constant-acceleration transfer function and its Jacobian (``Ekf::predict``),
  with no omega x v term and no IMU biases, and the covariance grown by
  ``Q * dt`` with robot_localization's default process noise;
- each measurement predicted to, then corrected (``FilterBase::processMeasurement``),
  with H selecting the measured members, angle innovations wrapped, the
  Mahalanobis gate in sigmas (``checkMahalanobisThreshold``: reject when the
  squared distance reaches n_sigmas^2, whatever the dimension) and the Joseph form;
- the filter initialised from its first measurement, the other members at the
  default 1e-9 variance;
- the IMU used as a measurement: the gyro as the body rates, the accelerometer
  as the body acceleration after ``prepareAcceleration`` removes gravity with
  the filter's current orientation (the GoPro has no orientation output).

robot_localization assumes gravity along -z of its world frame. agrumi's world
is a tag's frame, tilted, so the filter runs in a level frame made from
``fusion.initial_gravity``, as a careful ROS user would set up with a static
transform: this favours ``rl``, it does not handicap it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from .fusion import (
    FusedTrajectory,
    ImuSamples,
    NoiseModel,
    PoseMeasurements,
    check_overlap,
    initial_gravity,
)
from .geometry import level_rotation, skew
from .imu import GRAVITY_M_S2, noise_std_discrete

N_RL = 15
X_, RPY, V_, W_, A_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
#: FilterBase::reset()'s process noise (per second; the filter adds Q * dt)
DEFAULT_Q_DIAG = (0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02, 0.01, 0.01, 0.015)


@dataclass(frozen=True)
class RlOptions:
    """robot_localization's parameters that matter here. Rejection thresholds
    are in sigmas (its ``*_rejection_threshold``; its default is no gate). The
    pose gate defaults to the square root of the ESKF's chi-square gate, so
    both filters reject the same outliers on the first step."""

    process_noise_diag: tuple[float, ...] = DEFAULT_Q_DIAG
    initial_covariance: float = 1e-9
    pose_rejection_sigmas: float = 4.74
    twist_rejection_sigmas: float = np.inf
    accel_rejection_sigmas: float = np.inf
    gravity_m_s2: float = GRAVITY_M_S2
    #: not in robot_localization: add the -omega x v term its body-frame velocity
    #: lacks, to measure what that flaw costs (docs/benchmarks.md)
    omega_cross_v: bool = False


def rpy_of(R: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw of R = Rz(yaw) Ry(pitch) Rx(roll) (tf2's setRPY), (N,3)."""
    return Rotation.from_matrix(R).as_euler("xyz")


def rot_of(rpy: np.ndarray) -> np.ndarray:
    return Rotation.from_euler("xyz", rpy).as_matrix()


def euler_rate_matrix(rpy: np.ndarray) -> np.ndarray:
    """E with world angular velocity = E @ d(rpy)/dt: a small world-frame
    rotation dtheta changes rpy by E^-1 dtheta (singular at pitch +-90 deg)."""
    _, p, y = rpy
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])


def pose_measurements_rl(meas: PoseMeasurements, T_imu_cam: np.ndarray, R_lw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The camera poses as robot_localization pose messages of the IMU (base_link)
    in the level frame: (M,6) [x y z roll pitch yaw] and (M,6,6) covariances,
    first-order from [p_cam, world rotation vector]."""
    T_ci = np.linalg.inv(T_imu_cam)
    R_wi = meas.R @ T_ci[:3, :3]
    lever = np.einsum("nij,j->ni", meas.R, T_ci[:3, 3])  # R_W_cam t_cam_imu
    p_l = (meas.p + lever) @ R_lw.T
    rpy = rpy_of(R_lw @ R_wi)
    z = np.concatenate([p_l, rpy], axis=1)
    cov = np.empty((len(z), 6, 6))
    for k in range(len(z)):
        J = np.zeros((6, 6))
        J[0:3, 0:3] = R_lw
        J[0:3, 3:6] = -R_lw @ skew(lever[k])
        J[3:6, 3:6] = np.linalg.solve(euler_rate_matrix(rpy[k]), R_lw)
        cov[k] = J @ meas.cov[k] @ J.T
    return z, cov


# -- the filter, compiled with numba (a Python loop over 200 IMU samples a second
# took 20 s for 10 minutes); x is the 15-state, P its covariance ------------------------
@njit(cache=True)
def rl_transfer(x, dt, omega_cross_v=False):
    """``Ekf::predict``'s transfer function and its Jacobian at state x."""
    r, p, y = x[3], x[4], x[5]
    vx, vy, vz, vp, vyaw = x[6], x[7], x[8], x[10], x[11]
    ax, ay, az = x[12], x[13], x[14]
    sp, cp = np.sin(p), np.cos(p)
    cpi = 1.0 / cp
    tp = sp * cpi
    sr, cr, sy, cy = np.sin(r), np.cos(r), np.sin(y), np.cos(y)
    F = np.eye(N_RL)
    Rb = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                   [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                   [-sp, cp * sr, cp * cr]])
    F[0:3, 6:9] = Rb * dt
    F[0:3, 12:15] = 0.5 * Rb * dt * dt
    F[3, 9], F[3, 10], F[3, 11] = dt, sr * tp * dt, cr * tp * dt
    F[4, 10], F[4, 11] = cr * dt, -sr * dt
    F[5, 10], F[5, 11] = sr * cpi * dt, cr * cpi * dt
    for i in range(3):
        F[6 + i, 12 + i] = dt
    h = 0.5 * dt * dt
    v, a = np.array([vx, vy, vz]), np.array([ax, ay, az])
    # the partial derivatives of ekf.cpp, written as d(Rb)/d(angle) @ (v dt + a dt^2 / 2)
    u = v * dt + a * h
    dR_dr = np.array([[0.0, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr],
                      [0.0, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr],
                      [0.0, cp * cr, -cp * sr]])
    dR_dp = np.array([[-cy * sp, cy * cp * sr, cy * cp * cr],
                      [-sy * sp, sy * cp * sr, sy * cp * cr],
                      [-cp, -sp * sr, -sp * cr]])
    dR_dy = np.array([[-sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr],
                      [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                      [0.0, 0.0, 0.0]])
    J = F.copy()
    J[0:3, 3], J[0:3, 4], J[0:3, 5] = dR_dr @ u, dR_dp @ u, dR_dy @ u
    J[3, 3] = 1.0 + (cr * tp * vp - sr * tp * vyaw) * dt
    J[3, 4] = (cpi * cpi * sr * vp + cpi * cpi * cr * vyaw) * dt
    J[4, 3] = (-sr * vp - cr * vyaw) * dt
    J[5, 3] = (cr * cpi * vp - sr * cpi * vyaw) * dt
    J[5, 4] = (sr * tp * cpi * vp + cr * tp * cpi * vyaw) * dt
    if omega_cross_v:
        # v += -(w x v) dt: linear in v for a given w, so it goes into F; J also has d/dw
        w = x[9:12]
        Sw = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
        Sv = np.array([[0.0, -vz, vy], [vz, 0.0, -vx], [-vy, vx, 0.0]])
        F[6:9, 6:9] -= Sw * dt
        J[6:9, 6:9] = F[6:9, 6:9]
        J[6:9, 9:12] = Sv * dt
    return F, J


@njit(cache=True)
def _wrap_rpy(x):
    for i in range(3, 6):
        x[i] = (x[i] + np.pi) % (2 * np.pi) - np.pi


@njit(cache=True)
def rl_predict(x, P, Q, dt, omega_cross_v=False):
    """``Ekf::predict``: "only want to carry out a prediction if it's forward in time"."""
    if dt <= 0:
        return x, P
    F, J = rl_transfer(x, dt, omega_cross_v)
    xn = F @ x
    _wrap_rpy(xn)
    return xn, J @ P @ J.T + dt * Q


@njit(cache=True)
def rl_correct(x, P, idx, z, R, sigmas):
    """``Ekf::correct`` for the members ``idx``: (x, P, accepted)."""
    n = len(idx)
    R = R.copy()
    for i in range(n):
        # negative -> absolute; tiny -> 1e-9, as correct() does
        R[i, i] = max(abs(R[i, i]), 1e-9)
    PHt = np.empty((N_RL, n))
    for j in range(n):
        PHt[:, j] = P[:, idx[j]]
    HPHt = np.empty((n, n))
    for i in range(n):
        HPHt[i] = PHt[idx[i]]
    S_inv = np.linalg.inv(HPHt + R)
    K = PHt @ S_inv
    innov = np.empty(n)
    for i in range(n):
        innov[i] = z[i] - x[idx[i]]
        if 3 <= idx[i] < 6:
            innov[i] = (innov[i] + np.pi) % (2 * np.pi) - np.pi
    if innov @ S_inv @ innov >= sigmas * sigmas:  # checkMahalanobisThreshold
        return x, P, False
    xn = x + K @ innov
    G = np.eye(N_RL)
    for j in range(n):
        G[:, idx[j]] -= K[:, j]
    Pn = G @ P @ G.T + K @ R @ K.T
    _wrap_rpy(xn)
    return xn, Pn, True


@njit(cache=True)
def _rl_run(times, kind, index, zp, Rp, gyro, accel, Rg, Ra, Q, P_init, pose_sigmas, twist_sigmas, accel_sigmas, g,
            omega_cross_v, xs, Ps, since):
    """``FilterBase::processMeasurement`` over the events in time order: poses
    (kind 0), IMU samples (1; the twist, then the acceleration) and output
    instants (2: the state predicted there, the filter left as it is). The
    first pose initialises the members it measures, the rest stay at P_init."""
    x = np.zeros(N_RL)
    P = np.eye(N_RL) * P_init
    pose_idx, twist_idx, acc_idx = np.arange(0, 6), np.arange(9, 12), np.arange(12, 15)
    t_last, started = 0.0, False
    last_pose = -np.inf
    accepted = rejected = 0
    for e in range(len(times)):
        t, k, i = times[e], kind[e], index[e]
        if k == 2:
            if started:
                xs[i], Ps[i] = rl_predict(x, P, Q, t - t_last, omega_cross_v)
                since[i] = t - last_pose
            else:  # before the first pose: nothing known
                xs[i], Ps[i] = x, P
            continue
        if not started:
            if k != 0:
                continue  # the IMU alone cannot place the gripper: wait for a pose
            x[0:6] = zp[i]
            P[0:6, 0:6] = Rp[i]
            t_last, started, last_pose = t, True, t
            accepted += 1
            continue
        x, P = rl_predict(x, P, Q, t - t_last, omega_cross_v)
        t_last = max(t, t_last)
        if k == 0:
            x, P, ok = rl_correct(x, P, pose_idx, zp[i], Rp[i], pose_sigmas)
            if ok:
                accepted += 1
                last_pose = t
            else:
                rejected += 1
        else:
            # gravity comes off with the orientation the filter holds (prepareAcceleration:
            # R^T (0, 0, g) is g times the bottom row of R)
            r, p = x[3], x[4]
            acc = accel[i] - g * np.array([-np.sin(p), np.cos(p) * np.sin(r), np.cos(p) * np.cos(r)])
            x, P, _ = rl_correct(x, P, twist_idx, gyro[i], Rg, twist_sigmas)
            x, P, _ = rl_correct(x, P, acc_idx, acc, Ra, accel_sigmas)
    return accepted, rejected


def fuse_rl(imu: ImuSamples, meas: PoseMeasurements, t_query: np.ndarray, T_imu_cam: np.ndarray, noise: NoiseModel,
            options: RlOptions = RlOptions()) -> FusedTrajectory:
    """robot_localization's EKF over the poses and the IMU; the camera pose at
    ``t_query``. The filter starts at the first pose (before it, the IMU alone
    cannot place the gripper), as it does when the pose topic comes first."""
    from .compiled import light_optimisation, wait_for_warm_up

    wait_for_warm_up()  # a background compile of the kernels, if one runs, is not done twice
    check_overlap(imu, meas)
    R_ic = T_imu_cam[:3, :3]
    g_w = initial_gravity(imu, meas, R_ic)
    R_lw = level_rotation(g_w)
    zp, Rp = pose_measurements_rl(meas, T_imu_cam, R_lw)
    rate = 1.0 / float(np.median(np.diff(imu.t)))
    # the IMU message's covariances: the white noise per sample
    Rg = np.eye(3) * noise_std_discrete(noise.gyro_noise_density, rate) ** 2
    Ra = np.eye(3) * noise_std_discrete(noise.accel_noise_density, rate) ** 2
    # events in time order: poses (kind 0), IMU samples (kind 1), queries (kind 2)
    K, M, N = len(t_query), len(meas.t), len(imu.t)
    times = np.concatenate([meas.t, imu.t, t_query]).astype(float)
    kind = np.concatenate([np.zeros(M, np.int64), np.ones(N, np.int64), np.full(K, 2, np.int64)])
    index = np.concatenate([np.arange(M), np.arange(N), np.arange(K)]).astype(np.int64)
    order = np.lexsort((kind, times))
    o = options
    xs, Ps, since = np.zeros((K, N_RL)), np.zeros((K, N_RL, N_RL)), np.full(K, np.inf)
    c = np.ascontiguousarray
    with light_optimisation():
        accepted, rejected = _rl_run(times[order], kind[order], index[order], c(zp), c(Rp), c(imu.gyro, float),
                                     c(imu.accel, float), Rg, Ra, np.diag(o.process_noise_diag).astype(float),
                                     float(o.initial_covariance), float(o.pose_rejection_sigmas),
                                     float(o.twist_rejection_sigmas), float(o.accel_rejection_sigmas),
                                     float(o.gravity_m_s2), bool(o.omega_cross_v), xs, Ps, since)
    # back to the world frame and the camera
    R_wl = R_lw.T
    R_wi = R_wl @ rot_of(xs[:, RPY])
    p_w = xs[:, X_] @ R_wl.T
    out_R = R_wi @ R_ic
    out_p = p_w + np.einsum("nij,j->ni", R_wi, T_imu_cam[:3, 3])
    pos_std = np.sqrt(np.linalg.eigvalsh(Ps[:, X_, X_])[:, -1])
    E = np.stack([euler_rate_matrix(r) for r in xs[:, RPY]]) if K else np.zeros((0, 3, 3))
    rot_cov = E @ Ps[:, RPY, RPY] @ np.swapaxes(E, 1, 2)
    rot_std = np.degrees(np.sqrt(np.linalg.eigvalsh(rot_cov)[:, -1]))
    zeros = np.zeros((K, 3))
    return FusedTrajectory(np.asarray(t_query, float), out_p, out_R, zeros, zeros.copy(), g_w, np.zeros(3),
                           pos_std, rot_std, since, int(accepted), int(rejected))
