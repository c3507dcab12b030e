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

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .geometry import skew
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
def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices (N,3,3) of rotation vectors (N,3)."""
    return Rotation.from_rotvec(phi).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (N,3) of rotation matrices (N,3,3)."""
    return Rotation.from_matrix(R).as_rotvec()


def _skew_n(v: np.ndarray) -> np.ndarray:
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _exp1(phi: np.ndarray) -> np.ndarray:
    """Rodrigues for one vector: scipy's per-call overhead is 20x this in a loop."""
    a = np.sqrt(phi @ phi)
    K = skew(phi)
    if a < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(a) / a) * K + ((1 - np.cos(a)) / (a * a)) * (K @ K)


def _log1(R: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    a = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if a < 1e-7:
        return w / 2
    if a > np.pi - 1e-4:
        return Rotation.from_matrix(R).as_rotvec()
    return w * (a / (2 * np.sin(a)))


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
    sample at its middle. All intervals advance together, one piece at a time."""
    cuts = np.union1d(imu.t[(imu.t > t_events[0]) & (imu.t < t_events[-1])], t_events)
    mid = (cuts[:-1] + cuts[1:]) / 2
    h = np.diff(cuts)
    w = np.stack([np.interp(mid, imu.t, imu.gyro[:, j]) for j in range(3)], axis=1) - bg0
    a = np.stack([np.interp(mid, imu.t, imu.accel[:, j]) for j in range(3)], axis=1) - ba0
    seg = np.searchsorted(t_events, mid, side="right") - 1  # interval of each piece
    E = len(t_events) - 1
    first = np.searchsorted(seg, np.arange(E))
    count = np.bincount(seg, minlength=E)
    dR = np.tile(np.eye(3), (E, 1, 1))
    dv, dp = np.zeros((E, 3)), np.zeros((E, 3))
    dR_dbg = np.zeros((E, 3, 3))
    dv_dba, dv_dbg, dp_dba, dp_dbg = (np.zeros((E, 3, 3)) for _ in range(4))
    cov = np.zeros((E, 9, 9))
    qg = noise.gyro_noise_density ** 2
    qa = noise.accel_noise_density ** 2
    I3 = np.eye(3)
    for j in range(int(count.max()) if E else 0):
        e = np.flatnonzero(count > j)
        k = first[e] + j
        hk, wk, ak = h[k], w[k], a[k]
        Rk = dR[e]
        Ra = np.einsum("nij,nj->ni", Rk, ak)
        Rax = Rk @ _skew_n(ak)
        dRk = so3_exp(wk * hk[:, None])
        Jr = I3 - 0.5 * _skew_n(wk * hk[:, None])
        h1, h2 = hk[:, None, None], (0.5 * hk * hk)[:, None, None]
        # noise propagation, state [dphi, dv, dp] (Forster eq. 62)
        A = np.tile(np.eye(9), (len(e), 1, 1))
        A[:, 0:3, 0:3] = np.swapaxes(dRk, 1, 2)
        A[:, 3:6, 0:3] = -Rax * h1
        A[:, 6:9, 0:3] = -Rax * h2
        A[:, 6:9, 3:6] = I3 * h1
        Bg = np.zeros((len(e), 9, 3))
        Bg[:, 0:3] = Jr * h1
        Ba = np.zeros((len(e), 9, 3))
        Ba[:, 3:6] = Rk * h1
        Ba[:, 6:9] = Rk * h2
        # white noise of density q over a piece of length h: covariance q / h on the rate
        cov[e] = (A @ cov[e] @ np.swapaxes(A, 1, 2)
                  + (qg / hk)[:, None, None] * Bg @ np.swapaxes(Bg, 1, 2)
                  + (qa / hk)[:, None, None] * Ba @ np.swapaxes(Ba, 1, 2))
        # bias Jacobians (Forster, appendix B)
        dp_dba[e] += dv_dba[e] * h1 - Rk * h2
        dp_dbg[e] += dv_dbg[e] * h1 - Rax @ dR_dbg[e] * h2
        dv_dba[e] -= Rk * h1
        dv_dbg[e] -= Rax @ dR_dbg[e] * h1
        dR_dbg[e] = np.swapaxes(dRk, 1, 2) @ dR_dbg[e] - Jr * h1
        dp[e] += dv[e] * hk[:, None] + 0.5 * Ra * (hk * hk)[:, None]
        dv[e] += Ra * hk[:, None]
        dR[e] = Rk @ dRk
    return _Preint(np.diff(t_events), dR, dv, dp, dR_dbg, dv_dba, dv_dbg, dp_dba, dp_dbg, cov)


# -- the filter and smoother -------------------------------------------------------------
@dataclass
class _Nominal:
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    ba: np.ndarray
    bg: np.ndarray
    g: np.ndarray

    def plus(self, d: np.ndarray) -> "_Nominal":
        return _Nominal(self.p + d[P_], self.v + d[V_], _exp1(d[TH]) @ self.R, self.ba + d[BA], self.bg + d[BG], self.g + d[G_])

    def minus(self, o: "_Nominal") -> np.ndarray:
        return np.concatenate([self.p - o.p, self.v - o.v, _log1(self.R @ o.R.T), self.ba - o.ba, self.bg - o.bg, self.g - o.g])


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


def fuse(imu: ImuSamples, meas: PoseMeasurements, t_query: np.ndarray, T_imu_cam: np.ndarray, noise: NoiseModel,
         options: FusionOptions = FusionOptions()) -> FusedTrajectory:
    """Filter (and with ``options.smooth``, smooth) the IMU with the pose
    measurements; the camera pose at ``t_query`` (session clock)."""
    check_overlap(imu, meas)
    R_ic, t_ic = T_imu_cam[:3, :3], T_imu_cam[:3, 3]
    # events: measurements and queries, in time order; the first one starts the filter
    lo, hi = imu.t[0], imu.t[-1]
    mk = (meas.t >= lo) & (meas.t <= hi)
    tq = np.clip(t_query, lo, hi)
    times = np.concatenate([meas.t[mk], tq])
    kind = np.concatenate([np.flatnonzero(mk), -1 - np.arange(len(tq))])  # >= 0: measurement index; < 0: query
    order = np.lexsort((kind < 0, times))  # a measurement before a query at the same instant
    times, kind = times[order], kind[order]
    t_ev = np.concatenate([[times[0]], times])  # event 0 is the initial state
    g0 = initial_gravity(imu, meas, R_ic)
    pre = preintegrate(imu, t_ev, np.zeros(3), np.zeros(3), noise)

    # the first state: the first measurement's pose, at rest
    j0 = int(np.flatnonzero(mk)[0])
    R0 = meas.R[j0] @ R_ic.T
    x = _Nominal(meas.p[j0] - R0 @ t_ic, np.zeros(3), R0, np.zeros(3), np.zeros(3), g0)
    o = options
    P = np.diag(np.concatenate([np.full(3, o.init_pos_std), np.full(3, o.init_vel_std), np.full(3, o.init_rot_std),
                                np.full(3, o.init_ba_std), np.full(3, o.init_bg_std), np.full(3, o.init_g_std)]) ** 2)
    E = len(times)
    xs_post, Ps_post, Ps_prior, Fs, xs_prior = [x], [P], [None], [None], [None]
    last_update = -np.inf
    since = np.full(E, np.inf)
    accepted = rejected = run_rejected = 0
    qba, qbg = noise.accel_random_walk ** 2, noise.gyro_random_walk ** 2
    I3 = np.eye(3)
    for k in range(E):
        d = pre.dt[k]
        # bias-corrected pre-integration (first order about the pre-integration's zero bias)
        dR = pre.dR[k] @ _exp1(pre.dR_dbg[k] @ x.bg)
        dv = pre.dv[k] + pre.dv_dba[k] @ x.ba + pre.dv_dbg[k] @ x.bg
        dp = pre.dp[k] + pre.dp_dba[k] @ x.ba + pre.dp_dbg[k] @ x.bg
        Ri = x.R
        xn = _Nominal(x.p + x.v * d + 0.5 * x.g * d * d + Ri @ dp, x.v + x.g * d + Ri @ dv, Ri @ dR, x.ba, x.bg, x.g)
        Rj = xn.R
        F = np.eye(N_STATE)
        F[P_, V_] = I3 * d
        F[P_, TH] = -skew(Ri @ dp)
        F[P_, BA] = Ri @ pre.dp_dba[k]
        F[P_, BG] = Ri @ pre.dp_dbg[k]
        F[P_, G_] = I3 * (0.5 * d * d)
        F[V_, TH] = -skew(Ri @ dv)
        F[V_, BA] = Ri @ pre.dv_dba[k]
        F[V_, BG] = Ri @ pre.dv_dbg[k]
        F[V_, G_] = I3 * d
        F[TH, BG] = Rj @ pre.dR_dbg[k]
        # pre-integration noise into the world frame: [dphi (at j), dv, dp] -> [th, v, p]
        Q = np.zeros((N_STATE, N_STATE))
        T = np.zeros((9, 9))
        T[0:3, 6:9] = Ri  # p  <- dp
        T[3:6, 3:6] = Ri  # v  <- dv
        T[6:9, 0:3] = Rj  # th <- dphi
        Q[0:9, 0:9] = T @ pre.cov[k] @ T.T
        Q[BA, BA] = I3 * (qba * d)
        Q[BG, BG] = I3 * (qbg * d)
        Pp = F @ P @ F.T + Q
        x, P = xn, Pp
        xs_prior.append(x)  # states are never changed in place
        Ps_prior.append(Pp)
        Fs.append(F)
        j = kind[k]
        if j >= 0:
            # pose measurement of the camera: T_world_cam = T_world_imu T_imu_cam
            Rc = x.R @ R_ic
            pc = x.p + x.R @ t_ic
            r = np.concatenate([meas.p[j] - pc, _log1(meas.R[j] @ Rc.T)])
            H = np.zeros((6, N_STATE))
            H[0:3, P_] = I3
            H[0:3, TH] = -skew(x.R @ t_ic)
            H[3:6, TH] = I3
            PHt = P @ H.T
            S = H @ PHt + meas.cov[j]
            Sinv_r = np.linalg.solve(S, r)
            if r @ Sinv_r <= o.gate_chi2 or run_rejected >= o.gate_reset:
                K = np.linalg.solve(S, PHt.T).T
                x = x.plus(K @ r)
                IKH = np.eye(N_STATE) - K @ H
                P = IKH @ P @ IKH.T + K @ meas.cov[j] @ K.T  # Joseph form: stays symmetric positive
                last_update = times[k]
                accepted += 1
                run_rejected = 0
            else:
                rejected += 1
                run_rejected += 1
        since[k] = times[k] - last_update
        xs_post.append(x)
        Ps_post.append(P)

    if options.smooth:
        xs, Ps = _rts(xs_post, Ps_post, xs_prior, Ps_prior, Fs)
    else:
        xs, Ps = xs_post, Ps_post
    # queries back in their order
    qk = np.flatnonzero(kind < 0)
    qi = -1 - kind[qk]
    K = len(t_query)
    out_p, out_R = np.zeros((K, 3)), np.zeros((K, 3, 3))
    out_ba, out_bg = np.zeros((K, 3)), np.zeros((K, 3))
    pstd, rstd, snc = np.zeros(K), np.zeros(K), np.zeros(K)
    for k, i in zip(qk, qi):
        s, Pk = xs[k + 1], Ps[k + 1]
        out_R[i] = s.R @ R_ic
        out_p[i] = s.p + s.R @ t_ic
        out_ba[i], out_bg[i] = s.ba, s.bg
        # the camera's position covariance includes the lever arm's share of rotation
        Jp = np.zeros((3, N_STATE))
        Jp[:, P_] = I3
        Jp[:, TH] = -skew(s.R @ t_ic)
        pstd[i] = np.sqrt(np.linalg.eigvalsh(Jp @ Pk @ Jp.T)[-1])
        rstd[i] = np.degrees(np.sqrt(np.linalg.eigvalsh(Pk[TH, TH])[-1]))
        snc[i] = since[k]
    last = xs[-1] if not options.smooth else xs[1]
    Pl = Ps[-1] if not options.smooth else Ps[1]
    return FusedTrajectory(np.asarray(t_query, float), out_p, out_R, out_ba, out_bg, last.g.copy(),
                           np.sqrt(np.diag(Pl)[G_]), pstd, rstd, snc, accepted, rejected)


def _rts(xs_post, Ps_post, xs_prior, Ps_prior, Fs):
    """Rauch-Tung-Striebel on the error state, about the filter's estimates."""
    n = len(xs_post)
    xs, Ps = [None] * n, [None] * n
    xs[-1], Ps[-1] = xs_post[-1], Ps_post[-1]
    for k in range(n - 2, -1, -1):
        Pp = Ps_prior[k + 1]
        C = np.linalg.solve(Pp, Fs[k + 1] @ Ps_post[k]).T  # P_k F^T Pp^-1 (both symmetric)
        d = C @ xs[k + 1].minus(xs_prior[k + 1])
        xs[k] = xs_post[k].plus(d)
        Ps[k] = Ps_post[k] + C @ (Ps[k + 1] - Pp) @ C.T
    return xs, Ps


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
