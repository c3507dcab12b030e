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


# -- time offsets ---------------------------------------------------------------------
def body_rates(t: np.ndarray, R: np.ndarray, max_dt: float, lag: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean angular velocity in the body frame between rotations ``lag`` samples
    apart that are at most ``lag * max_dt`` apart in time: (start times, end
    times, (n,3) rad/s). A longer lag averages the pose noise down."""
    dt = t[lag:] - t[:-lag]
    ok = (dt > 0) & (dt <= lag * max_dt)
    w = so3_log(np.einsum("nji,njk->nik", R[:-lag], R[lag:]))  # R_a^T R_b
    return t[:-lag][ok], t[lag:][ok], w[ok] / dt[ok, None]


@dataclass(frozen=True)
class OffsetEstimate:
    offset_s: float  # the gyro at t + offset matches the rates at t
    std_s: float
    n: int
    rms_rad_s: float


def estimate_time_offset(t_gyro: np.ndarray, gyro: np.ndarray, t_a: np.ndarray, t_b: np.ndarray, rate: np.ndarray,
                         span_s: float = 1.0, step_s: float = 0.0025) -> OffsetEstimate:
    """Offset o such that the gyro over [t_a + o, t_b + o] averages to the angular
    velocity ``rate`` (n,3, in the gyro's frame) that poses give over [t_a, t_b].

    Coarse: the mean squared difference of the vectors, the gyro's constant bias
    removed (a plain cross-correlation favours shifts that put the gyro's
    fastest twists under any rotation, and the external cameras mostly see the
    gripper when it turns slowly), over +-``span_s``. Fine: the same cost near
    its minimum, minimised by a parabola, with rates whose residual is far out
    (a flipped pose) left out; the standard deviation comes from the
    Gauss-Newton curvature and the residual."""
    # the gyro's running integral: its mean over any interval is a difference
    G = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (gyro[1:] + gyro[:-1]) * np.diff(t_gyro)[:, None], axis=0)])
    span = (t_b - t_a)[:, None]

    def mean_gyro(o: float, m: np.ndarray) -> np.ndarray:
        ga = np.stack([np.interp(t_a[m] + o, t_gyro, G[:, j]) for j in range(3)], axis=1)
        gb = np.stack([np.interp(t_b[m] + o, t_gyro, G[:, j]) for j in range(3)], axis=1)
        return (gb - ga) / span[m]

    def inside(o: float) -> np.ndarray:
        return (t_a + o > t_gyro[0]) & (t_b + o < t_gyro[-1])

    grid = np.arange(-span_s, span_s + step_s / 2, step_s)
    score = np.full(len(grid), np.inf)
    masks = [inside(o) for o in grid]
    cover = np.array([m.sum() for m in masks])
    for k, (o, m) in enumerate(zip(grid, masks)):
        # only shifts that keep nearly all the rates over the IMU: a shift that
        # keeps a few can match them by chance
        if cover[k] < max(20, 0.9 * cover.max()):
            continue
        r = mean_gyro(o, m) - rate[m]
        score[k] = np.mean(np.sum((r - np.median(r, axis=0)) ** 2, axis=1))
    if not np.isfinite(score).any():
        raise InputError("time offset: the IMU and the poses do not overlap within the search span")
    o0 = grid[int(np.argmin(score))]

    def cost(o: float, keep=None):
        m = inside(o) if keep is None else inside(o) & keep
        r = np.zeros_like(rate)
        r[m] = mean_gyro(o, m) - rate[m]
        r[m] -= np.median(r[m], axis=0)  # the gyro bias
        return r, m

    r, m = cost(o0)
    e = np.linalg.norm(r, axis=1)
    keep = m & (e < max(5 * np.median(e[m]), 1e-6))
    fine = o0 + np.arange(-2 * step_s, 2 * step_s + 1e-9, step_s / 5)
    c = np.array([np.sum(cost(o, keep)[0] ** 2) for o in fine])
    k = int(np.clip(np.argmin(c), 1, len(fine) - 2))
    a, b, cc = c[k - 1], c[k], c[k + 1]
    h = fine[1] - fine[0]
    den = a - 2 * b + cc
    o = fine[k] + (0.5 * h * (a - cc) / den if den > 0 else 0.0)
    r, m = cost(o, keep)
    n = int(m.sum())
    sigma2 = np.sum(r ** 2) / max(3 * n - 4, 1)
    # the residual's derivative in o: (gyro(t_b + o) - gyro(t_a + o)) / span
    ga = np.stack([np.interp(t_a[m] + o, t_gyro, gyro[:, j]) for j in range(3)], axis=1)
    gb = np.stack([np.interp(t_b[m] + o, t_gyro, gyro[:, j]) for j in range(3)], axis=1)
    J = (gb - ga) / span[m]
    std = float(np.sqrt(sigma2 / max(np.sum(J ** 2), 1e-12)))
    return OffsetEstimate(float(o), std, n, float(np.sqrt(sigma2)))


def gyro_attitude(t_gyro: np.ndarray, gyro: np.ndarray, bias: np.ndarray):
    """The gyro integrated from its first sample (bias removed): a function of
    times (on the gyro's clock, inside its span) giving (n,3,3) rotations of
    the gyro frame at those times relative to its first sample. Its ``span``
    attribute is (first, last) sample time. Integrate once and time every
    pose source against it."""
    w = gyro - bias
    h = np.diff(t_gyro)
    steps = Rotation.from_rotvec(0.5 * (w[1:] + w[:-1]) * h[:, None]).as_matrix()
    R = np.empty((len(t_gyro), 3, 3))
    R[0] = np.eye(3)
    for k in range(len(h)):  # a product in time order: no vectorised form
        R[k + 1] = R[k] @ steps[k]

    def at(t: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(t_gyro, t, side="right") - 1, 0, len(h) - 1)
        part = Rotation.from_rotvec(0.5 * (w[k] + w[k + 1]) * (t - t_gyro[k])[:, None]).as_matrix()
        return R[k] @ part
    at.span = (float(t_gyro[0]), float(t_gyro[-1]))
    return at


def attitude_time_offset(attitude, t_pose: np.ndarray, R_world_gyro: np.ndarray, rot_var: np.ndarray, guess: float, span_s: float = 0.01,
                         step_s: float = 0.001, window_s: float = 2.0) -> OffsetEstimate | None:
    """Refine a pose source's time offset o (gyro time = pose time + o) against
    the gyro's integrated attitude, with every pose rather than rates.

    Rates difference pairs of rotations and need two or more markers to be
    quiet enough; the attitude uses each pose once. Within a window of
    ``window_s`` the poses' rotation (``R_world_gyro``, the gyro frame in the
    world) times the integrated gyro's inverse is one constant rotation when o
    is right; a wrong o leaves a residual of about omega * error that the
    constant cannot absorb. o minimises the residuals weighted by the poses'
    rotation variances (``rot_var``, rad^2), poses whose residual is far out
    left out, over ``guess`` +- ``span_s``; a parabola and the curvature give
    the value and its standard deviation. The gyro's clock alone times it, so
    it does not lean on any other camera. ``attitude`` is ``gyro_attitude``'s
    function. None with fewer than 30 poses."""
    at = attitude
    lo, hi = at.span[0] + span_s + 0.05, at.span[1] - span_s - 0.05
    m = (t_pose + guess > lo) & (t_pose + guess < hi)
    win = np.floor((t_pose - t_pose[0]) / window_s).astype(int)
    m &= np.bincount(win, weights=m, minlength=win.max() + 1)[win] >= 3  # a window fits a rotation: 3 poses at least
    if m.sum() < 30:
        return None
    tp, Rp, wt, wi = t_pose[m], R_world_gyro[m], 1.0 / rot_var[m], win[m]

    def residuals(o: float) -> np.ndarray:
        A = Rp @ np.swapaxes(at(tp + o), 1, 2)  # constant within a window when o is right
        e = np.empty((len(tp), 3))
        for w in np.unique(wi):
            j = wi == w
            U, _, Vt = np.linalg.svd(np.einsum("n,nij->ij", wt[j], A[j]))
            R0 = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt  # the weighted chordal mean
            e[j] = so3_log(np.einsum("ji,njk->nik", R0, A[j]))
        return e

    e0 = np.sum(residuals(guess) ** 2, axis=1) * wt
    keep = e0 < 16 * np.median(e0)  # 4 robust sigmas: flipped or blurred poses out
    grid = guess + np.arange(-span_s, span_s + step_s / 2, step_s)
    cost = np.array([np.sum(np.sum(residuals(o)[keep] ** 2, axis=1) * wt[keep]) for o in grid])
    k = int(np.clip(np.argmin(cost), 1, len(grid) - 2))
    a, b, c = cost[k - 1], cost[k], cost[k + 1]
    den = a - 2 * b + c
    if den <= 0:
        return None
    o = grid[k] + 0.5 * step_s * (a - c) / den
    n = int(keep.sum())
    # cost ~ chi2: scaled by its value per degree of freedom, var(o) = 2 / cost''
    scale = b / max(3 * n - 3 * len(np.unique(wi[keep])) - 1, 1)
    std = float(np.sqrt(2 * scale / (den / step_s ** 2)))
    return OffsetEstimate(float(o), std, n, float(np.sqrt(np.median(e0[keep] / wt[keep]))))


def storage_clock_offset(t_onboard: np.ndarray, t_cam_storage: np.ndarray, t_pose: np.ndarray, p_pose: np.ndarray,
                         R_pose: np.ndarray, span: tuple[float, float], step_s: float = 0.002,
                         min_views: int = 30) -> OffsetEstimate | None:
    """An external camera's clock offset o (session = camera time + o) without the
    IMU: the static storage marker, placed in the world through that camera's
    pose of the on-board camera at session time t - o and the on-board camera's
    view of the marker at t, must stay in one place. o minimises the spread of
    those world positions (median distance to their median; then a parabola
    and a Gauss-Newton standard deviation). None when fewer than ``min_views``
    on-board views of the marker fall where the camera has consecutive poses."""
    from scipy.spatial.transform import Slerp

    slerp = Slerp(t_pose, Rotation.from_matrix(R_pose))
    dt_pose = np.diff(t_pose)
    gap_ok = dt_pose < 1.6 * np.median(dt_pose)

    def world(o: float):
        tau = t_onboard - o
        ok = (tau > t_pose[0]) & (tau < t_pose[-1])
        k = np.clip(np.searchsorted(t_pose, tau), 1, len(t_pose) - 1)
        ok &= gap_ok[k - 1]  # between two consecutive poses only
        P = np.stack([np.interp(tau[ok], t_pose, p_pose[:, j]) for j in range(3)], axis=1)
        return P + np.einsum("nij,nj->ni", slerp(tau[ok]).as_matrix(), t_cam_storage[ok]), ok

    grid = np.arange(span[0], span[1] + step_s / 2, step_s)
    cost = np.full(len(grid), np.inf)
    for k, o in enumerate(grid):
        sw, ok = world(o)
        if ok.sum() >= min_views:
            cost[k] = np.median(np.linalg.norm(sw - np.median(sw, axis=0), axis=1))
    if not np.isfinite(cost).any():
        return None
    k = int(np.clip(np.argmin(cost), 1, len(grid) - 2))
    a, b, c = cost[k - 1], cost[k], cost[k + 1]
    den = a - 2 * b + c
    o = grid[k] + (0.5 * step_s * (a - c) / den if den > 0 and np.isfinite(a + c) else 0.0)
    sw, ok = world(o)
    r = sw - np.median(sw, axis=0)
    inl = np.linalg.norm(r, axis=1) < 3 * np.median(np.linalg.norm(r, axis=1))
    h = 1e-3
    sw_h, ok_h = world(o + h)
    # the derivative of each world position in o, on the views present at both shifts
    _, io, ih = np.intersect1d(np.flatnonzero(ok), np.flatnonzero(ok_h), return_indices=True)
    J = (sw_h[ih] - sw[io]) / h
    keep = inl[io]
    n = int(keep.sum())
    sigma2 = np.sum(r[io][keep] ** 2) / max(3 * n - 4, 1)
    std = float(np.sqrt(sigma2 / max(np.sum(J[keep] ** 2), 1e-12)))
    return OffsetEstimate(float(o), std, n, float(np.sqrt(sigma2)))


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
    rest. Scaled to standard gravity."""
    m = (imu.t >= meas.t[0]) & (imu.t <= meas.t[-1])
    if m.sum() < 10:
        raise InputError("gravity: fewer than 10 IMU samples inside the span of the poses")
    from scipy.spatial.transform import Slerp

    R_wc = Slerp(meas.t, Rotation.from_matrix(meas.R))(imu.t[m]).as_matrix()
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
                  Xpost, Rpost, Ppost, Xprior, Rprior, since):
    """The filter over the events; kind[k] >= 0 is a pose measurement's index.
    Fills the posteriors, the prior nominal states (index k + 1 is event k; 0
    the initial state) and the time since the last update; returns (accepted,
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
            if r @ S_inv @ r <= gate or run >= gate_reset:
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
    with _small_pages():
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
    j0 = int(np.flatnonzero(mk)[0])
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
    accepted, rejected = _eskf_forward(
        times, kind, *pre_args, f64(meas.p, float), f64(meas.R, float), f64(meas.cov, float), R_ic, t_ic, x0, R0, P0,
        qba, qbg, float(o.gate_chi2), int(o.gate_reset), Xs, Rs, Ps, Xpr, Rpr, since)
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
                           np.sqrt(np.diag(Ps[last])[G_]), pstd, rstd, snc, int(accepted), int(rejected))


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
