"""Trajectory fusion: the on-board IMU with the external cameras' marker poses
(pure math on arrays; ``track.py`` reads and writes the files).

State (error-state Kalman filter on SO(3), the IMU frame in the world): position
p, velocity v, rotation R, accelerometer bias b_a, gyroscope bias b_g and the
gravity vector g, which is a state because the world is the frame of a tag and
is not level. The error state is [dp, dv, dtheta, db_a, db_g, dg] (18), with the
rotation error in the world frame, R = Exp(dtheta) R_est, as marker_poses.csv's
covariance is.

The filter steps from event to event (pose measurements and output instants),
not from IMU sample to IMU sample: the IMU samples between two events are
pre-integrated in one vectorised pass (Forster et al., "On-Manifold
Preintegration", 2017) with first-order corrections for the bias, which is what
lets a 10-minute session fuse and smooth in seconds in Python. The smoother is
a Rauch-Tung-Striebel backward pass over the same events.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from .errors import InputError
from .imu import GRAVITY_M_S2

#: state blocks of the 18-dim error state
P_, V_, TH, BA, BG, G_ = (slice(3 * k, 3 * k + 3) for k in range(6))
N_STATE = 18
#: gate of a pose measurement: chi-square, 6 dof, 99.9 %
GATE_CHI2_6 = 22.458


@dataclass(frozen=True)
class NoiseModel:
    """Continuous-time IMU noise densities (Kalibr's convention)."""

    gyro_noise_density: float
    accel_noise_density: float
    gyro_random_walk: float
    accel_random_walk: float


@dataclass(frozen=True)
class ImuSamples:
    """IMU samples on the session clock: t (N,), gyro (N,3) rad/s, accel (N,3) m/s^2."""

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray


@dataclass(frozen=True)
class PoseMeasurements:
    """Poses of the on-board camera in the world on the session clock, sorted by
    time: t (M,), p (M,3), R (M,3,3), cov (M,6,6) over [p, world rotation], and
    the index of the camera each came from (M,)."""

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    cov: np.ndarray
    source: np.ndarray


@dataclass
class FusedTrajectory:
    """The IMU's state at the query instants, and the on-board camera's pose."""

    t: np.ndarray
    p: np.ndarray  # (K,3) camera position in the world
    R: np.ndarray  # (K,3,3) camera rotation
    bias_accel: np.ndarray  # (K,3)
    bias_gyro: np.ndarray  # (K,3)
    gravity: np.ndarray  # (3,) at the end (filter) or smoothed
    gravity_std: np.ndarray  # (3,)
    pos_std: np.ndarray  # (K,) m, square root of the largest eigenvalue of the camera position covariance
    rot_std_deg: np.ndarray  # (K,) deg, the same for rotation
    since_update: np.ndarray  # (K,) s since the last accepted pose measurement (inf before the first)
    accepted: int = 0
    rejected: int = 0
    #: (M,) each pose measurement's normalised innovation squared in the
    #: forward pass (chi-square with 6 dof when the model holds), gated or not
    nis: np.ndarray | None = None


# -- SO(3) helpers, vectorised -----------------------------------------------------------
def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (N,3) of rotation matrices (N,3,3)."""
    return Rotation.from_matrix(R).as_rotvec()


def _skew_n(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


# compiled one-vector versions for the kernels below
@njit(cache=True)
def _skew3(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@njit(cache=True)
def _mm3(a, b):
    """3x3 @ 3x3 by hand: for matrices this small a BLAS call costs 20x the arithmetic."""
    c = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            c[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return c


@njit(cache=True)
def _mv3(a, v):
    return np.array([a[0, 0] * v[0] + a[0, 1] * v[1] + a[0, 2] * v[2],
                     a[1, 0] * v[0] + a[1, 1] * v[1] + a[1, 2] * v[2],
                     a[2, 0] * v[0] + a[2, 1] * v[1] + a[2, 2] * v[2]])


@njit(cache=True)
def _exp3(phi):
    a = np.sqrt(phi @ phi)
    K = _skew3(phi)
    if a < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(a) / a) * K + ((1 - np.cos(a)) / (a * a)) * _mm3(K, K)


@njit(cache=True)
def _log3(R):
    c = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1) / 2, -1.0), 1.0)
    a = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if a < 1e-7:
        return w / 2
    if a < np.pi - 1e-4:
        return w * (a / (2 * np.sin(a)))
    # near pi: the axis from the symmetric part, its sign from w
    B = (R + np.eye(3)) / 2
    k = np.argmax(np.diag(B))
    axis = B[:, k] / np.sqrt(max(B[k, k], 1e-300))
    if axis @ w < 0:
        axis = -axis
    return axis * a


# -- input checks ---------------------------------------------------------------------
def check_imu(t: np.ndarray, max_gap_s: float, name: str = "IMU") -> None:
    """Stop on IMU time going backwards or a gap the filter would integrate blindly."""
    dt = np.diff(t)
    back = np.flatnonzero(dt <= 0)
    if len(back):
        k = back[0]
        raise InputError(f"{name}: timestamps go backwards or repeat at sample {k + 1} (from 0) "
                         f"(t = {t[k + 1]:.6f} s after {t[k]:.6f} s); {len(back)} such samples")
    gaps = np.flatnonzero(dt > max_gap_s)
    if len(gaps):
        k = gaps[0]
        raise InputError(f"{name}: a gap of {dt[k]:.3f} s from t = {t[k]:.3f} s (sample {k}), longer than the "
                         f"{max_gap_s:g} s limit; {len(gaps)} such gaps (raise --max-imu-gap to bridge them)")


def check_overlap(imu: ImuSamples, meas: PoseMeasurements) -> None:
    if len(meas.t) == 0:
        raise InputError("poses: no pose measurements to fuse")
    if meas.t[-1] < imu.t[0] or meas.t[0] > imu.t[-1]:
        raise InputError(f"no overlap in time: the IMU covers {imu.t[0]:.3f}..{imu.t[-1]:.3f} s and the poses "
                         f"{meas.t[0]:.3f}..{meas.t[-1]:.3f} s (on the same clock, after the time offsets)")


# -- pre-integration ------------------------------------------------------------------
@dataclass
class _Preint:
    dt: np.ndarray  # (E,) interval lengths
    dR: np.ndarray  # (E,3,3)
    dv: np.ndarray
    dp: np.ndarray
    dR_dbg: np.ndarray  # (E,3,3) right-perturbation Jacobian
    dv_dba: np.ndarray
    dv_dbg: np.ndarray
    dp_dba: np.ndarray
    dp_dbg: np.ndarray
    cov: np.ndarray  # (E,9,9) over [dphi, dv, dp]


def preintegrate(imu: ImuSamples, t_events: np.ndarray, bg0: np.ndarray, ba0: np.ndarray, noise: NoiseModel) -> _Preint:
    """Pre-integrated IMU between consecutive ``t_events`` (E+1 times -> E intervals).

    The IMU is cut at every event; each piece uses the linearly interpolated
    sample at its middle."""
    cuts = np.union1d(imu.t[(imu.t > t_events[0]) & (imu.t < t_events[-1])], t_events)
    mid = (cuts[:-1] + cuts[1:]) / 2
    h = np.diff(cuts)
    w = np.stack([np.interp(mid, imu.t, imu.gyro[:, j]) for j in range(3)], axis=1) - bg0
    a = np.stack([np.interp(mid, imu.t, imu.accel[:, j]) for j in range(3)], axis=1) - ba0
    seg = np.searchsorted(t_events, mid, side="right") - 1  # interval of each piece
    E = len(t_events) - 1
    out = _Preint(np.diff(t_events), np.tile(np.eye(3), (E, 1, 1)), np.zeros((E, 3)), np.zeros((E, 3)),
                  *(np.zeros((E, 3, 3)) for _ in range(5)), np.zeros((E, 9, 9)))
    _preintegrate_pieces(seg, h, w, a, noise.gyro_noise_density ** 2, noise.accel_noise_density ** 2, out.dR, out.dv,
                         out.dp, out.dR_dbg, out.dv_dba, out.dv_dbg, out.dp_dba, out.dp_dbg, out.cov)
    return out


@njit(cache=True)
def _left9(D, M1, M2, h, X, out):
    """out = A X for the pre-integration's noise transition A (see below), by
    its blocks: most of A is zero or the identity."""
    for j in range(9):
        for i in range(3):
            c0, c1, c2 = X[0, j], X[1, j], X[2, j]
            out[i, j] = D[i, 0] * c0 + D[i, 1] * c1 + D[i, 2] * c2
            out[3 + i, j] = M1[i, 0] * c0 + M1[i, 1] * c1 + M1[i, 2] * c2 + X[3 + i, j]
            out[6 + i, j] = M2[i, 0] * c0 + M2[i, 1] * c1 + M2[i, 2] * c2 + h * X[3 + i, j] + X[6 + i, j]


@njit(cache=True)
def _preintegrate_pieces(seg, h, w, a, qg, qa, dR, dv, dp, dR_dbg, dv_dba, dv_dbg, dp_dba, dp_dbg, cov):
    """Forster's recursion over the pieces in time order, restarting at each
    interval, into the given arrays (dR identity, the rest zero)."""
    I3 = np.eye(3)
    B, C = np.empty((9, 9)), np.empty((9, 9))
    for k in range(len(h)):
        e, hk, h2 = seg[k], h[k], 0.5 * h[k] * h[k]
        Rk = dR[e].copy()
        Ra = _mv3(Rk, a[k])
        Rax = _mm3(Rk, _skew3(a[k]))
        dRk = _exp3(w[k] * hk)
        Jr = I3 - 0.5 * _skew3(w[k] * hk)
        # noise propagation, state [dphi, dv, dp] (Forster eq. 62): C = A cov A^T,
        # as A (A cov)^T, with A = [dRk^T 0 0; -Rax h I 0; -Rax h^2/2 hI I]
        D, M1, M2 = dRk.T.copy(), -Rax * hk, -Rax * h2
        _left9(D, M1, M2, hk, cov[e], B)
        _left9(D, M1, M2, hk, B.T, C)
        # white noise of density q over a piece of length h: covariance q / h on
        # the rate, through B_g = [Jr h; 0; 0] and B_a = [0; Rk h; Rk h^2/2]
        # (Rk Rk^T = I, so B_a B_a^T needs no product)
        C[0:3, 0:3] += (qg * hk) * _mm3(Jr, Jr.T)
        for i in range(3):
            C[3 + i, 3 + i] += qa * hk
            C[3 + i, 6 + i] += qa * h2
            C[6 + i, 3 + i] += qa * h2
            C[6 + i, 6 + i] += qa * h2 * h2 / hk
        cov[e] = C
        # bias Jacobians (Forster, appendix B)
        RaxJ = _mm3(Rax, dR_dbg[e])
        dp_dba[e] += dv_dba[e] * hk - Rk * h2
        dp_dbg[e] += dv_dbg[e] * hk - RaxJ * h2
        dv_dba[e] -= Rk * hk
        dv_dbg[e] -= RaxJ * hk
        dR_dbg[e] = _mm3(dRk.T, dR_dbg[e]) - Jr * hk
        dp[e] += dv[e] * hk + Ra * h2
        dv[e] += Ra * hk
        dR[e] = _mm3(Rk, dRk)


def initial_gravity(imu: ImuSamples, meas: PoseMeasurements, R_imu_cam: np.ndarray) -> np.ndarray:
    """Gravity in the world frame: the specific force rotated into the world,
    averaged over the session, is -g plus the mean acceleration, which is
    (v_end - v_start) / duration, about zero for a hand that starts and ends at
    rest. Scaled to standard gravity. Poses whose rotation is not measured
    (position-only: a rotation std over 0.1 rad) are left out, and of poses
    at one instant the first is taken."""
    good = np.trace(meas.cov[:, 3:6, 3:6], axis1=1, axis2=2) < 3 * 0.1 ** 2
    if good.sum() < 2:
        good[:] = True
    t_r, first = np.unique(meas.t[good], return_index=True)
    R_r = meas.R[good][first]
    if len(t_r) < 2:
        raise InputError("gravity: fewer than 2 poses with a rotation to turn the specific force into the world")
    m = (imu.t >= t_r[0]) & (imu.t <= t_r[-1])
    if m.sum() < 10:
        raise InputError("gravity: fewer than 10 IMU samples inside the span of the poses")
    from scipy.spatial.transform import Slerp

    R_wc = Slerp(t_r, Rotation.from_matrix(R_r))(imu.t[m]).as_matrix()
    f_w = np.einsum("nij,jk,nk->ni", R_wc, R_imu_cam.T, imu.accel[m])
    g = -f_w.mean(axis=0)
    return g / np.linalg.norm(g) * GRAVITY_M_S2


@dataclass(frozen=True)
class FusionOptions:
    """Priors of the first state and the gate; defaults suit a hand-held gripper."""

    smooth: bool = True
    gate_chi2: float = GATE_CHI2_6
    #: after this many pose measurements in a row fail the gate, the filter is
    #: the one that is wrong (it drifted while a twist outran it): take the next
    #: one anyway, or it would coast and reject everything after
    gate_reset: int = 5
    init_pos_std: float = 0.05
    init_vel_std: float = 0.5
    init_rot_std: float = 0.05
    init_ba_std: float = 0.1
    init_bg_std: float = 0.01
    init_g_std: float = 0.3


# -- the filter and smoother: compiled kernels over preallocated arrays -----------------------
# A step costs about 50k flops on 18x18 matrices; in plain numpy the per-call
# overhead made it 250 us and a 10-minute session took 20 s. Compiled with
# numba (cache=True: once per install), it meets >= 200x real time.
# Nominal state rows: [p 0:3, v 3:6, b_a 6:9, b_g 9:12, g 12:15] plus R (3,3);
# error state: [p, v, theta, b_a, b_g, g] (P_, V_, TH, BA, BG, G_).


@njit(cache=True)
def _transition(x, R, d, dR0, dv0, dp0, dR_dbg, dv_dba, dv_dbg, dp_dba, dp_dbg, pcov, qba, qbg):
    """One step: the prior nominal state (x, R), the error-state transition F and
    its noise Q, from the posterior (x, R) and the interval's pre-integration."""
    ba, bg, g = x[6:9], x[9:12], x[12:15]
    # bias-corrected pre-integration (first order about the pre-integration's zero bias)
    dR = _mm3(dR0, _exp3(_mv3(dR_dbg, bg)))
    dv = dv0 + _mv3(dv_dba, ba) + _mv3(dv_dbg, bg)
    dp = dp0 + _mv3(dp_dba, ba) + _mv3(dp_dbg, bg)
    Rdp, Rdv = _mv3(R, dp), _mv3(R, dv)
    xn = x.copy()
    xn[0:3] = x[0:3] + x[3:6] * d + 0.5 * g * d * d + Rdp
    xn[3:6] = x[3:6] + g * d + Rdv
    Rn = _mm3(R, dR)
    F = np.eye(18)
    I3 = np.eye(3)
    F[0:3, 3:6] = I3 * d
    F[0:3, 6:9] = -_skew3(Rdp)
    F[0:3, 9:12] = _mm3(R, dp_dba)
    F[0:3, 12:15] = _mm3(R, dp_dbg)
    F[0:3, 15:18] = I3 * (0.5 * d * d)
    F[3:6, 6:9] = -_skew3(Rdv)
    F[3:6, 9:12] = _mm3(R, dv_dba)
    F[3:6, 12:15] = _mm3(R, dv_dbg)
    F[3:6, 15:18] = I3 * d
    F[6:9, 12:15] = _mm3(Rn, dR_dbg)
    # pre-integration noise into the world frame: [dphi (at j), dv, dp] -> [p, v, theta]
    T = np.zeros((9, 9))
    T[0:3, 6:9] = R
    T[3:6, 3:6] = R
    T[6:9, 0:3] = Rn
    Q = np.zeros((18, 18))
    Q[0:9, 0:9] = T @ pcov @ T.T
    Q[9:12, 9:12] = I3 * (qba * d)
    Q[12:15, 12:15] = I3 * (qbg * d)
    return xn, Rn, F, Q


@njit(cache=True)
def _propagate(F, P, Q, FP, out):
    """out = F P F^T + Q, and FP = F P, for a transition whose rows 9: are the
    identity's (only p, v and theta move): half the flops of the dense products.
    ``out`` may be ``P``."""
    FP[9:18, :] = P[9:18, :]
    FP[0:9, :] = 0.0
    for i in range(9):
        for k in range(18):
            f = F[i, k]
            for j in range(18):
                FP[i, j] += f * P[k, j]
    for i in range(18):
        for j in range(9):
            s = 0.0
            for k in range(18):
                s += FP[i, k] * F[j, k]
            out[i, j] = s + Q[i, j]
        for j in range(9, 18):
            out[i, j] = FP[i, j] + Q[i, j]


@njit(cache=True)
def _chol_solve(A, B):
    """A^-1 B for a symmetric positive definite A, by its Cholesky factor."""
    L = np.linalg.cholesky(A)
    n, m = B.shape
    Y = B.copy()
    for i in range(n):  # L Y = B
        for k in range(i):
            lik = L[i, k]
            for j in range(m):
                Y[i, j] -= lik * Y[k, j]
        inv = 1.0 / L[i, i]
        for j in range(m):
            Y[i, j] *= inv
    for i in range(n - 1, -1, -1):  # L^T X = Y
        for k in range(i + 1, n):
            lki = L[k, i]
            for j in range(m):
                Y[i, j] -= lki * Y[k, j]
        inv = 1.0 / L[i, i]
        for j in range(m):
            Y[i, j] *= inv
    return Y


@njit(cache=True)
def _eskf_forward(times, kind, dts, dR, dv, dp, dR_dbg, dv_dba, dv_dbg, dp_dba, dp_dbg, pcov,
                  mp, mR, mcov, R_ic, t_ic, x0, R0, P0, qba, qbg, gate, gate_reset,
                  Xpost, Rpost, Ppost, Xprior, Rprior, since, nis):
    """The filter over the events; kind[k] >= 0 is a pose measurement's index.
    Fills the posteriors, the prior nominal states (index k + 1 is event k; 0
    the initial state), the time since the last update and each pose's
    normalised innovation squared (NaN at queries); returns (accepted,
    rejected). The prior covariances are not kept: the smoother recomputes
    them, which costs less than the memory."""
    E = len(times)
    x, R, P = x0.copy(), R0.copy(), P0.copy()
    Xpost[0], Rpost[0], Ppost[0] = x, R, P
    Xprior[0], Rprior[0] = x, R
    FP = np.empty((18, 18))
    last = -np.inf
    accepted = rejected = run = 0
    for k in range(E):
        x, R, F, Q = _transition(x, R, dts[k], dR[k], dv[k], dp[k], dR_dbg[k], dv_dba[k], dv_dbg[k], dp_dba[k],
                                 dp_dbg[k], pcov[k], qba, qbg)
        _propagate(F, P, Q, FP, P)
        Xprior[k + 1], Rprior[k + 1] = x, R
        j = kind[k]
        if j >= 0:
            # pose measurement of the camera: T_world_cam = T_world_imu T_imu_cam
            lever = _mv3(R, t_ic)
            r = np.empty(6)
            r[0:3] = mp[j] - (x[0:3] + lever)
            r[3:6] = _log3(_mm3(mR[j], _mm3(R, R_ic).T))
            # H = [I 0 -[lever]x 0 ...; 0 0 I 0 ...]: P H^T from P's columns without a product
            Lx = _skew3(lever)  # H's block is -[lever]x, and its transpose is +[lever]x
            Pth = np.ascontiguousarray(P[:, 6:9])
            PHt = np.empty((18, 6))
            PHt[:, 0:3] = P[:, 0:3] + Pth @ Lx
            PHt[:, 3:6] = Pth
            S = np.empty((6, 6))
            S[0:3, :] = PHt[0:3, :] - Lx @ np.ascontiguousarray(PHt[6:9, :])
            S[3:6, :] = PHt[6:9, :]
            S_inv = np.linalg.inv(S + mcov[j])
            nis[k] = r @ S_inv @ r
            if nis[k] <= gate or run >= gate_reset:
                K = PHt @ S_inv
                dx = K @ r
                x = x.copy()
                x[0:6] += dx[0:6]
                x[6:15] += dx[9:18]
                R = _mm3(_exp3(dx[6:9]), R)
                # with the optimal gain the Joseph form equals P - K H P; it is
                # written so, and made symmetric, at a tenth of the flops
                P = P - K @ PHt.T
                P = 0.5 * (P + P.T)
                last = times[k]
                accepted += 1
                run = 0
            else:
                rejected += 1
                run += 1
        since[k] = times[k] - last
        Xpost[k + 1], Rpost[k + 1], Ppost[k + 1] = x, R, P
    return accepted, rejected


@njit(cache=True)
def _rts_backward(Xs, Rs, Ps, Xprior, Rprior, dts, dR, dv, dp, dR_dbg, dv_dba, dv_dbg, dp_dba, dp_dbg, pcov, qba, qbg):
    """Rauch-Tung-Striebel on the error state, about the filter's estimates, in
    place: (Xs, Rs, Ps) come in as the posteriors and leave smoothed."""
    d = np.empty(18)
    FP, Pp = np.empty((18, 18)), np.empty((18, 18))
    for k in range(len(Xs) - 2, -1, -1):
        # the transition from the filter's posterior k (Xs[k] is still that: it is smoothed below)
        _, _, F, Q = _transition(Xs[k], Rs[k], dts[k], dR[k], dv[k], dp[k], dR_dbg[k], dv_dba[k], dv_dbg[k],
                                 dp_dba[k], dp_dbg[k], pcov[k], qba, qbg)
        _propagate(F, Ps[k], Q, FP, Pp)  # the prior covariance, as the filter had it
        C = _chol_solve(Pp, FP).T  # P_k F^T Pp^-1 (both symmetric)
        d[0:6] = Xs[k + 1, 0:6] - Xprior[k + 1, 0:6]
        d[6:9] = _log3(_mm3(Rs[k + 1], Rprior[k + 1].T))
        d[9:18] = Xs[k + 1, 6:15] - Xprior[k + 1, 6:15]
        dx = C @ d
        Ps[k] = Ps[k] + C @ (Ps[k + 1] - Pp) @ C.T
        Xs[k, 0:6] += dx[0:6]
        Xs[k, 6:15] += dx[9:18]
        Rs[k] = _mm3(_exp3(dx[6:9]), Rs[k])


@contextlib.contextmanager
def _small_pages():
    """numpy asks the kernel for huge pages for arrays of 4 MB and more. On a
    virtual machine a huge-page fault can cost milliseconds: on ours a
    10-minute fusion spent 3-8 s of system time in them against 1-2 s of
    arithmetic (docs/benchmarks.md). The filter's arrays are written once, so
    huge pages gain nothing here; numpy's setting is restored after."""
    try:
        from numpy._core.multiarray import _set_madvise_hugepage
    except ImportError:  # numpy 1.x
        try:
            from numpy.core.multiarray import _set_madvise_hugepage
        except ImportError:
            _set_madvise_hugepage = None
    if _set_madvise_hugepage is None:
        yield
        return
    before = _set_madvise_hugepage(False)
    try:
        yield
    finally:
        _set_madvise_hugepage(before)


def fuse(imu: ImuSamples, meas: PoseMeasurements, t_query: np.ndarray, T_imu_cam: np.ndarray, noise: NoiseModel,
         options: FusionOptions = FusionOptions()) -> FusedTrajectory:
    """Filter (and with ``options.smooth``, smooth) the IMU with the pose
    measurements; the camera pose at ``t_query`` (session clock)."""
    from .compiled import light_optimisation, wait_for_warm_up

    wait_for_warm_up()  # a background compile of these kernels, if one runs, is not done twice
    with _small_pages(), light_optimisation():
        return _fuse(imu, meas, t_query, T_imu_cam, noise, options)


def _fuse(imu: ImuSamples, meas: PoseMeasurements, t_query: np.ndarray, T_imu_cam: np.ndarray, noise: NoiseModel,
          options: FusionOptions) -> FusedTrajectory:
    check_overlap(imu, meas)
    R_ic, t_ic = np.ascontiguousarray(T_imu_cam[:3, :3], float), np.ascontiguousarray(T_imu_cam[:3, 3], float)
    # events: measurements and queries, in time order; the first one starts the filter
    lo, hi = imu.t[0], imu.t[-1]
    mk = (meas.t >= lo) & (meas.t <= hi)
    tm, jm = meas.t[mk], np.flatnonzero(mk)
    tq = np.clip(t_query, lo, hi)
    # a query at a measurement's instant (fuse's default output) takes that
    # measurement's state (the last one there) instead of an event of its own
    pos = np.searchsorted(tm, tq, side="right") - 1
    same = (pos >= 0) & (tm[np.maximum(pos, 0)] == tq)
    extra = np.flatnonzero(~same)
    times = np.concatenate([tm, tq[extra]])
    kind = np.concatenate([jm, -1 - extra])  # >= 0: measurement index; < 0: query
    order = np.lexsort((kind < 0, times))  # a measurement before a query at the same instant
    times, kind = times[order], kind[order]
    rank = np.empty(len(order), int)
    rank[order] = np.arange(len(order))
    K = len(t_query)
    s = np.empty(K, int)  # the state index of each query (event k is state k + 1)
    s[extra] = rank[len(tm) + np.arange(len(extra))] + 1
    s[same] = rank[pos[same]] + 1
    t_ev = np.concatenate([[times[0]], times])  # event 0 is the initial state
    g0 = initial_gravity(imu, meas, R_ic)
    pre = preintegrate(imu, t_ev, np.zeros(3), np.zeros(3), noise)
    pre_args = (pre.dt, pre.dR, pre.dv, pre.dp, pre.dR_dbg, pre.dv_dba, pre.dv_dbg, pre.dp_dba, pre.dp_dbg, pre.cov)

    # the first state: the first measurement's pose, at rest
    # (of a pose whose rotation is measured: a position-only one's may be flipped)
    rot_ok = mk & (np.trace(meas.cov[:, 3:6, 3:6], axis1=1, axis2=2) < 3 * 0.1 ** 2)
    j0 = int(np.flatnonzero(rot_ok if rot_ok.any() else mk)[0])
    R0 = meas.R[j0] @ R_ic.T
    x0 = np.concatenate([meas.p[j0] - R0 @ t_ic, np.zeros(9), g0])
    o = options
    P0 = np.diag(np.concatenate([np.full(3, o.init_pos_std), np.full(3, o.init_vel_std), np.full(3, o.init_rot_std),
                                 np.full(3, o.init_ba_std), np.full(3, o.init_bg_std), np.full(3, o.init_g_std)]) ** 2)
    qba, qbg = noise.accel_random_walk ** 2, noise.gyro_random_walk ** 2
    f64 = np.ascontiguousarray
    n = len(times) + 1
    Xs, Rs, Ps = np.empty((n, 15)), np.empty((n, 3, 3)), np.empty((n, 18, 18))
    Xpr, Rpr = np.empty((n, 15)), np.empty((n, 3, 3))
    since = np.full(n - 1, np.inf)
    nis_ev = np.full(n - 1, np.nan)
    accepted, rejected = _eskf_forward(
        times, kind, *pre_args, f64(meas.p, float), f64(meas.R, float), f64(meas.cov, float), R_ic, t_ic, x0, R0, P0,
        qba, qbg, float(o.gate_chi2), int(o.gate_reset), Xs, Rs, Ps, Xpr, Rpr, since, nis_ev)
    nis = np.full(len(meas.t), np.nan)  # per measurement; NaN outside the IMU's span
    nis[kind[kind >= 0]] = nis_ev[kind >= 0]
    if options.smooth:
        _rts_backward(Xs, Rs, Ps, Xpr, Rpr, *pre_args, qba, qbg)
    snc = since[s - 1]
    Rw = Rs[s]
    lever = np.einsum("nij,j->ni", Rw, t_ic)
    out_R = Rw @ R_ic
    out_p = Xs[s, 0:3] + lever
    # the camera's position covariance includes the lever arm's share of rotation
    A = -_skew_n(lever)
    Pq = Ps[s]
    At = np.swapaxes(A, 1, 2)
    cov_p = Pq[:, P_, P_] + Pq[:, P_, TH] @ At + A @ Pq[:, TH, P_] + A @ Pq[:, TH, TH] @ At
    pstd = np.sqrt(np.linalg.eigvalsh(cov_p)[:, -1])
    rstd = np.degrees(np.sqrt(np.linalg.eigvalsh(Pq[:, TH, TH])[:, -1]))
    last = 1 if options.smooth else len(Xs) - 1  # smoothed: the start knows everything; filtered: the end
    return FusedTrajectory(np.asarray(t_query, float), out_p, out_R, Xs[s, 6:9], Xs[s, 9:12], Xs[last, 12:15].copy(),
                           np.sqrt(np.diag(Ps[last])[G_]), pstd, rstd, snc, int(accepted), int(rejected), nis)


def interpolate_markers(meas: PoseMeasurements, t_query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The marker-only baseline: positions interpolated linearly and rotations by
    SLERP between the measurements (poses of all cameras merged by time; at one
    instant the one with the smaller covariance), clamped at the ends. Returns p,
    R and the time to the nearest measurement."""
    from scipy.spatial.transform import Slerp

    # by time, then by covariance trace: np.unique keeps the first of each instant
    order = np.lexsort((np.trace(meas.cov, axis1=1, axis2=2), meas.t))
    t, first = np.unique(meas.t[order], return_index=True)
    keep = order[first]
    p, R = meas.p[keep], meas.R[keep]
    tq = np.clip(t_query, t[0], t[-1])
    P = np.stack([np.interp(tq, t, p[:, j]) for j in range(3)], axis=1)
    Rq = Slerp(t, Rotation.from_matrix(R))(tq).as_matrix()
    k = np.clip(np.searchsorted(t, t_query), 1, len(t) - 1)
    near = np.minimum(np.abs(t_query - t[k - 1]), np.abs(t[k] - t_query))
    return P, Rq, near
