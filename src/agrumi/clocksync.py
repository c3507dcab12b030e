"""Clock synchronisation: every clock's offset to the session clock.

The session clock is the on-board video's (docs/conventions.md). Three kinds
of clock are tied to it:

- **The IMU** (imu time = session time + o_imu). Only the on-board video holds
  the session clock, so the IMU is timed against it: the video's own
  frame-to-frame rotation (``flow``, written by ``agrumi segment``) against
  the gyro, over the whole session. The storage marker's rotation in the
  on-board camera, the old way, is kept as a cross-check: it is seen in a
  fifth of the frames at best, while the gripper is slow, and locked 140 ms
  off on repeated harvesting motion.
- **Each external camera** (session = camera time + o_cam). Its poses of the
  on-board camera against the gyro give d = o_cam + o_imu. Harvesting repeats,
  so the rates' cost has several near-equal minima: the whole plausible range
  (+-10 s: the cameras are started by hand) is searched, several candidates
  are kept, and the one the gyro's integrated attitude fits best with every
  pose is chosen; the margin to the runner-up is reported, and an ambiguous
  choice is a warning. A camera with few two-marker frames is timed from its
  single-marker poses too.
- **Cross-checks.** The storage marker's fixed place, seen by the on-board
  camera and placed through a camera's poses, gives o_cam without the IMU;
  two cameras that see the gripper at once give their relative offset from
  the positions. A check that is precise and disagrees is a warning.

Arrays in, arrays out: ``track`` reads the files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .fusion import FusionOptions, ImuSamples, NoiseModel, PoseMeasurements, fuse, so3_log

#: rates from rotations this long apart average the pose noise down (s)
RATE_WINDOW_S = 0.1
#: an external camera's clock is searched this far either side of the IMU's (s)
CAMERA_SPAN_S = 10.0
#: the IMU's clock is searched this far either side of session.yaml's offset (s)
IMU_SPAN_S = 1.0
#: candidates kept per clock, at least this far apart (s)
N_CANDIDATES, CANDIDATE_SEPARATION_S = 5, 0.05
#: the runner-up's cost over the chosen one's below this: ambiguous (a warning)
AMBIGUOUS_MARGIN = 1.5
#: a camera needs this many poses to be timed by the attitude
MIN_POSES = 30
#: a candidate offset must keep this share of the best one's poses over the IMU's span
MIN_COVER = 0.5
#: and, in the rates' search, this share of the most motion any shift keeps
MIN_MOTION_COVER = 0.8
#: frames with two or more body markers for rates from those alone; with
#: fewer, the single-marker poses give the rates too
MIN_RATE_FRAMES = 40
#: video rotations needed to time the IMU against the video
MIN_VIDEO_RATES = 100
#: the video's roll rate (rms, rad/s) above which the roll alone times the IMU
MIN_ROLL_RMS_RAD_S = 0.3
#: an IMU offset estimate worse than this is not trusted over session.yaml's (s)
MAX_IMU_OFFSET_STD_S = 0.01
#: a cross-check disagrees when it is this many of its sigmas off, and at least
#: CHECK_MIN_S: the checks catch a wrong candidate (on repeated motion, a
#: twist or more away: hundreds of ms to seconds). On correct clocks they were
#: seen up to 48 ms off in 3 of 16 varied layouts (the storage marker's place;
#: two cameras' positions, which a rig error biases), hence 100 ms; only
#: checks with a sigma under CHECK_MAX_STD_S can warn
CHECK_SIGMAS, CHECK_MIN_S, CHECK_MAX_STD_S = 4.0, 0.1, 0.005
#: the attitude refinement searches this far around the rates' estimate, at least (s)
REFINE_SPAN_S = 0.01
#: and the integrated gyro is compared with the poses over windows this long (s)
REFINE_WINDOW_S = 4.0
#: robust scale of the rates' residual in the coarse search (rad/s): a flipped
#: single-marker pose gives a rate of 10 rad/s or more and must not pick the shift
RATE_SCALE_RAD_S = 0.5


@dataclass(frozen=True)
class CameraPoses:
    """One external camera's usable poses of the on-board camera, on its own clock."""

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    cov: np.ndarray
    n_markers: np.ndarray


# -- the estimators ------------------------------------------------------------------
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


class RateMatch:
    """The gyro against angular rates from poses: rates ``rate`` (n,3, in the
    gyro's frame, or (n,d) components of them, with ``gyro`` the same
    components) over [t_a, t_b] on the poses' clock; an offset o puts them at
    [t_a + o, t_b + o] on the gyro's."""

    def __init__(self, t_gyro: np.ndarray, gyro: np.ndarray, t_a: np.ndarray, t_b: np.ndarray, rate: np.ndarray) -> None:
        self.t_gyro, self.gyro, self.t_a, self.t_b, self.rate = t_gyro, gyro, t_a, t_b, rate
        # the gyro's running integral: its mean over any interval is a difference
        self.G = np.concatenate([np.zeros((1, gyro.shape[1])), np.cumsum(0.5 * (gyro[1:] + gyro[:-1]) * np.diff(t_gyro)[:, None], axis=0)])
        self.span = (t_b - t_a)[:, None]

    def inside(self, o: float) -> np.ndarray:
        return (self.t_a + o > self.t_gyro[0]) & (self.t_b + o < self.t_gyro[-1])

    def mean_gyro(self, o: float, m: np.ndarray) -> np.ndarray:
        ga = np.stack([np.interp(self.t_a[m] + o, self.t_gyro, self.G[:, j]) for j in range(self.G.shape[1])], axis=1)
        gb = np.stack([np.interp(self.t_b[m] + o, self.t_gyro, self.G[:, j]) for j in range(self.G.shape[1])], axis=1)
        return (gb - ga) / self.span[m]

    def coarse(self, grid: np.ndarray, motion_cover: float = MIN_MOTION_COVER) -> np.ndarray:
        """A robust cost at each offset of ``grid`` (inf where too few rates
        fall over the IMU): the mean Cauchy loss of the residual vectors, the
        gyro's constant bias (their median) removed. A plain cross-correlation
        favours shifts that put the gyro's fastest twists under any rotation,
        and a squared loss lets one flipped pose pick the shift."""
        masks = [self.inside(o) for o in grid]
        # what a shift keeps over the IMU, counted by motion (squared rate):
        # a shift that keeps little of it can match by chance (stillness
        # matches stillness), and counting rates instead either excluded the
        # truth for a camera started seconds early (rates of its still start
        # fell off the IMU) or let shifts near the search's edge win
        energy = np.sum(self.rate ** 2, axis=1)
        cover = np.array([energy[m].sum() for m in masks])
        count = np.array([m.sum() for m in masks])
        cost = np.full(len(grid), np.inf)
        for k, (o, m) in enumerate(zip(grid, masks)):
            if count[k] < 20 or cover[k] < motion_cover * cover.max():
                continue
            r = self.mean_gyro(o, m) - self.rate[m]
            sq = np.sum((r - np.median(r, axis=0)) ** 2, axis=1)
            cost[k] = np.mean(np.log1p(sq / RATE_SCALE_RAD_S ** 2))
        return cost

    def _cost(self, o: float, keep=None):
        m = self.inside(o) if keep is None else self.inside(o) & keep
        r = np.zeros_like(self.rate)
        r[m] = self.mean_gyro(o, m) - self.rate[m]
        bias = np.median(r[m], axis=0) if m.any() else np.zeros(3)
        r[m] -= bias  # the gyro bias
        return r, m, bias

    def refine(self, o0: float, step_s: float) -> tuple[OffsetEstimate, np.ndarray]:
        """The offset near ``o0``: the squared cost with rates whose residual is
        far out (a flipped pose) left out, minimised by a parabola; the
        standard deviation from the Gauss-Newton curvature and the residual.
        Also the gyro bias (the residual's median) at that offset."""
        r, m, _ = self._cost(o0)
        e = np.linalg.norm(r, axis=1)
        keep = m & (e < max(5 * np.median(e[m]), 1e-6))
        fine = o0 + np.arange(-2 * step_s, 2 * step_s + 1e-9, step_s / 5)
        c = np.array([np.sum(self._cost(o, keep)[0] ** 2) for o in fine])
        k = int(np.clip(np.argmin(c), 1, len(fine) - 2))
        a, b, cc = c[k - 1], c[k], c[k + 1]
        h = fine[1] - fine[0]
        den = a - 2 * b + cc
        o = fine[k] + (0.5 * h * (a - cc) / den if den > 0 else 0.0)
        r, m, bias = self._cost(o, keep)
        n = int(m.sum())
        sigma2 = np.sum(r ** 2) / max(r.shape[1] * n - 4, 1)
        # the residual's derivative in o: (gyro(t_b + o) - gyro(t_a + o)) / span
        ga = np.stack([np.interp(self.t_a[m] + o, self.t_gyro, self.gyro[:, j]) for j in range(self.G.shape[1])], axis=1)
        gb = np.stack([np.interp(self.t_b[m] + o, self.t_gyro, self.gyro[:, j]) for j in range(self.G.shape[1])], axis=1)
        J = (gb - ga) / self.span[m]
        std = float(np.sqrt(sigma2 / max(np.sum(J ** 2), 1e-12)))
        return OffsetEstimate(float(o), std, n, float(np.sqrt(sigma2))), bias


def local_minima(grid: np.ndarray, cost: np.ndarray, k: int = N_CANDIDATES,
                 separation_s: float = CANDIDATE_SEPARATION_S) -> list[tuple[float, float]]:
    """The ``k`` lowest local minima of a cost over a grid, at least
    ``separation_s`` apart: [(offset, cost)], best first."""
    c = np.where(np.isfinite(cost), cost, np.inf)
    lo = np.r_[np.inf, c[:-1]]
    hi = np.r_[c[1:], np.inf]
    idx = np.flatnonzero((c <= lo) & (c <= hi) & np.isfinite(c))
    out: list[tuple[float, float]] = []
    for i in idx[np.argsort(c[idx], kind="stable")]:
        if all(abs(grid[i] - o) >= separation_s for o, _ in out):
            out.append((float(grid[i]), float(c[i])))
        if len(out) == k:
            break
    return out


def rate_candidates(match: RateMatch, center: float, span_s: float, step_s: float = 0.0025,
                    k: int = N_CANDIDATES, uncovered: int = 0) -> list[tuple[float, float]]:
    """The rates' best local minima over ``center`` +- ``span_s``; with
    ``uncovered`` > 0, also that many of the best minima among shifts that keep
    little motion over the IMU (for a judge that sees every pose)."""
    grid = center + np.arange(-span_s, span_s + step_s / 2, step_s)
    cands = local_minima(grid, match.coarse(grid), k)
    if uncovered:
        for o, c in local_minima(grid, match.coarse(grid, motion_cover=0.0), k + uncovered):
            if len(cands) < k + uncovered and all(abs(o - o2) >= CANDIDATE_SEPARATION_S for o2, _ in cands):
                cands.append((o, c))
    if not cands:
        raise InputError("time offset: the IMU and the poses do not overlap within the search span")
    return cands


def estimate_time_offset(t_gyro: np.ndarray, gyro: np.ndarray, t_a: np.ndarray, t_b: np.ndarray, rate: np.ndarray,
                         span_s: float = 1.0, step_s: float = 0.0025, center: float = 0.0) -> OffsetEstimate:
    """Offset o such that the gyro over [t_a + o, t_b + o] averages to the angular
    velocity ``rate`` (n,3, in the gyro's frame) that poses give over [t_a, t_b]:
    the rates' best minimum over ``center`` +- ``span_s``, refined
    (``RateMatch``). For one clock whose motion does not repeat; ``camera_offset``
    chooses among several minima."""
    match = RateMatch(t_gyro, gyro, t_a, t_b, rate)
    o0 = rate_candidates(match, center, span_s, step_s, k=1)[0][0]
    return match.refine(o0, step_s)[0]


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


def attitude_residuals(attitude, t_pose: np.ndarray, R_world_gyro: np.ndarray, weight: np.ndarray, window: np.ndarray,
                       o: float) -> np.ndarray:
    """(n,3) rotation residuals (rad) of poses against the integrated gyro at
    offset ``o``: within each ``window`` (an integer per pose) the poses'
    rotation times the gyro's inverse is one constant rotation (their
    ``weight``-ed chordal mean) when o is right."""
    A = R_world_gyro @ np.swapaxes(attitude(t_pose + o), 1, 2)
    e = np.empty((len(t_pose), 3))
    for w in np.unique(window):
        j = window == w
        U, _, Vt = np.linalg.svd(np.einsum("n,nij->ij", weight[j], A[j]))
        R0 = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
        e[j] = so3_log(np.einsum("ji,njk->nik", R0, A[j]))
    return e


def attitude_score(attitude, t_pose: np.ndarray, R_world_gyro: np.ndarray, rot_var: np.ndarray, o: float,
                   window_s: float = REFINE_WINDOW_S) -> tuple[float, int]:
    """How well the integrated gyro at offset ``o`` fits a camera's rotations:
    the mean of the poses' normalised squared residuals, each capped at 5
    sigmas (a flipped pose weighs no more than a wrong one), and the poses
    that fall over the gyro. Lower is better; a wrong candidate leaves
    residuals of about omega times its error."""
    lo, hi = attitude.span[0] + 0.05, attitude.span[1] - 0.05
    m = (t_pose + o > lo) & (t_pose + o < hi)
    if m.sum() < MIN_POSES:
        return np.inf, int(m.sum())
    win = np.floor((t_pose[m] - t_pose[m][0]) / window_s).astype(int)
    wt = 1.0 / rot_var[m]
    e = attitude_residuals(attitude, t_pose[m], R_world_gyro[m], wt, win, o)
    chi2 = np.sum(e ** 2, axis=1) * wt / 3
    return float(np.mean(np.minimum(chi2, 25.0))), int(m.sum())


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
        return attitude_residuals(at, tp, Rp, wt, wi, o)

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




# -- the session's clocks ----------------------------------------------------------------
def rate_lag(t: np.ndarray) -> tuple[int, float]:
    """Samples spanning RATE_WINDOW_S, and the median sample spacing."""
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    return max(1, int(round(RATE_WINDOW_S / dt))), dt


def pose_rates(t: np.ndarray, R: np.ndarray, R_imu_body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rates over RATE_WINDOW_S from poses of a body, in the IMU's frame."""
    lag, dt = rate_lag(t)
    ta, tb, w = body_rates(t, R, 1.5 * dt, lag)
    return ta, tb, w @ R_imu_body.T


def _margin(best: float, runner_up: float | None) -> float | None:
    if runner_up is None or not np.isfinite(runner_up):
        return None
    return float(runner_up / max(best, 1e-12))


def video_imu_offset(imu: ImuSamples, t_frames: np.ndarray, rotvec: np.ndarray, R_imu_cam: np.ndarray, center: float,
                     span_s: float = IMU_SPAN_S) -> dict | None:
    """o_imu (IMU time - session time) from the on-board video's frame-to-frame
    rotation (``rotvec``: (N,3) rad in the camera frame from frame k-1 to k,
    NaN where none; ``flow``) against the gyro, over ``center`` +- ``span_s``.
    None with fewer than MIN_VIDEO_RATES rotations."""
    k = np.flatnonzero(np.isfinite(rotvec[:, 0]))
    k = k[k >= 1]
    if len(k) < MIN_VIDEO_RATES:
        return None
    ta, tb = t_frames[k - 1], t_frames[k]
    w = rotvec[k] / (tb - ta)[:, None]  # camera frame
    gyro_cam = imu.gyro @ R_imu_cam
    # The roll about the optical axis only: translation past foliage 0.3-1 m
    # away shows up as rotation about x and y (1 rad/s in a twist; it put
    # the offset 11-16 ms off on its own, 1.4-1.7 ms with all three axes),
    # never as roll. Harvesting always twists; without roll, all three axes.
    if np.sqrt(np.mean(w[:, 2] ** 2)) > MIN_ROLL_RMS_RAD_S:
        w, gyro_cam = w[:, 2:], gyro_cam[:, 2:]
    match = RateMatch(imu.t, gyro_cam, ta, tb, w)
    cands = rate_candidates(match, center, span_s, k=3)
    est, _ = match.refine(cands[0][0], 0.0025)
    return {"estimate": est, "margin": _margin(cands[0][1], cands[1][1] if len(cands) > 1 else None),
            "candidates": [o for o, _ in cands]}


def camera_offset(imu: ImuSamples, cam: CameraPoses, R_imu_cam: np.ndarray, center: float,
                  span_s: float = CAMERA_SPAN_S) -> dict:
    """d = IMU time - camera time for one external camera, chosen among the
    rates' candidates by the integrated gyro's fit to every pose
    (``attitude_score``). Returns {"estimate", "bias", "margin", "candidates":
    [(d, attitude score)], "rates_from"} or {"dropped": why}."""
    if len(cam.t) < MIN_POSES:
        return {"dropped": f"only {len(cam.t)} frames with a body-marker pose; {MIN_POSES} are needed to find its clock offset"}
    multi = cam.n_markers >= 2
    # rates need quiet rotations: two-marker frames where there are enough,
    # else every pose (the robust cost copes with a flipped one)
    use = multi if multi.sum() >= MIN_RATE_FRAMES else np.ones(len(cam.t), bool)
    ta, tb, w = pose_rates(cam.t[use], cam.R[use], R_imu_cam)
    if len(ta) < 20:
        return {"dropped": f"only {len(ta)} pairs of poses {RATE_WINDOW_S:g} s apart; 20 are needed to find its clock offset"}
    match = RateMatch(imu.t, imu.gyro, ta, tb, w)
    rot_var = np.trace(cam.cov[:, 3:6, 3:6], axis1=1, axis2=2) / 3
    R_wg = cam.R @ R_imu_cam.T
    scored = []
    # the shifts that keep little motion over the IMU are judged too: a camera
    # that sees two markers only while the gripper is still (at the start,
    # before the IMU runs, and at the end) has its truth there (quick seed 110
    # of the varied simulator: cam1 locked 8.6 s off; the attitude, over every
    # pose, scores the truth 1.8 against 15-22)
    for o0, _ in rate_candidates(match, center, span_s, uncovered=3):
        est, bias = match.refine(o0, 0.0025)
        score, n = attitude_score(gyro_attitude(imu.t, imu.gyro, bias), cam.t, R_wg, rot_var, est.offset_s)
        scored.append((score, n, est, bias))
    n_max = max(n for _, n, _, _ in scored)
    # a candidate that leaves most poses off the IMU's span fits the rest by chance
    scored = sorted(scored, key=lambda x: (x[1] < MIN_COVER * n_max, x[0]))
    best = scored[0]
    runner = next((s for s in scored[1:] if s[1] >= MIN_COVER * n_max), None)
    return {"estimate": best[2], "bias": best[3], "margin": _margin(best[0], runner[0] if runner else None),
            "candidates": [(float(s[2].offset_s), float(s[0])) for s in scored],
            "rates_from": "two-or-more-marker frames" if use is multi else "every pose (few two-marker frames)"}


def relative_clock_offset(t0: np.ndarray, p0: np.ndarray, t1: np.ndarray, p1: np.ndarray, span_s: float = 2 * CAMERA_SPAN_S,
                          center: float = 0.0) -> float | None:
    """Offset o such that camera 1 at time t sees what camera 0 sees at t + o:
    the shift minimising the median distance between the two trajectories
    (``overlap_curve``), searched over ``center`` +- ``span_s`` at 10 ms, then
    at 1 ms. The default span: each camera within +-CAMERA_SPAN_S of the IMU
    (two cameras started 3 s apart were matched 1 s off with +-2 s, and the
    rig's bundle adjustment then fitted mismatched views: 5.5 px held out).
    A shift that overlays fewer than half the most pairs any shift does is
    not taken: a few pairs match by chance."""
    coarse = center + np.arange(-span_s, span_s, 0.01)
    pairs = np.array([np.count_nonzero((t1 + o > t0[0]) & (t1 + o < t0[-1])) for o in coarse])
    cost = overlap_curve(t0, p0, t1, p1, coarse)
    cost[pairs < MIN_COVER * pairs.max(initial=0)] = np.inf
    if not np.isfinite(cost).any():
        return None
    o0 = float(coarse[int(np.argmin(cost))])
    fine = o0 + np.arange(-0.015, 0.015, 0.001)
    cf = overlap_curve(t0, p0, t1, p1, fine)
    return float(fine[int(np.argmin(cf))]) if np.isfinite(cf).any() else o0


def _combine(estimates: list[tuple[float, float, str]]) -> tuple[float, float, str]:
    w = np.array([1 / s ** 2 for _, s, _ in estimates])
    o = float(np.sum(w * [e[0] for e in estimates]) / w.sum())
    return o, float(1 / np.sqrt(w.sum())), "; ".join(f"{how}: {e * 1e3:.1f} +- {sd * 1e3:.1f} ms" for e, sd, how in estimates)


def _check(name: str, value: float, std: float, against: float, warnings: list[str]) -> dict:
    """A cross-check's record; a warning when it is precise and disagrees."""
    off = value - against
    bad = std < CHECK_MAX_STD_S and abs(off) > max(CHECK_SIGMAS * std, CHECK_MIN_S)
    if bad:
        warnings.append(f"{name} disagrees: {value * 1e3:.1f} +- {std * 1e3:.1f} ms against {against * 1e3:.1f} ms")
    return {"check": name, "value_s": float(value), "std_s": float(std), "difference_s": float(off), "agrees": not bad}


@dataclass
class ClockInputs:
    """What the clocks are found from, on each source's own clock."""

    imu: ImuSamples
    cameras: dict[str, CameraPoses]
    T_imu_cam: np.ndarray
    noise: NoiseModel
    nominal_imu_s: float  # session.yaml's onboard.imu.time_offset_s
    #: the on-board video: frame times (session clock) and frame-to-frame rotations (N,3), or None
    video: tuple[np.ndarray, np.ndarray] | None = None
    #: the storage marker in the on-board video: times, R_storage_cam (N,3,3), x_cam_storage (N,3), or None
    storage: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    #: per camera, its ambiguous single-marker frames as position-only poses
    #: (IPPE's two solutions differ in rotation, hardly in position; the
    #: rotation's variance is set huge): they time a camera that mostly sees
    #: one marker, by its positions against the others' and the innovations
    position_only: dict[str, CameraPoses] | None = None


#: a clock from overlaid positions is good to about this before the innovations refine it (s)
OVERLAP_STD_S = 0.005


def _all_poses(c: ClockInputs, cam: str) -> CameraPoses:
    a, b = c.cameras[cam], (c.position_only or {}).get(cam)
    if b is None or not len(b.t):
        return a
    t = np.concatenate([a.t, b.t])
    o = np.argsort(t, kind="stable")
    return CameraPoses(t[o], *(np.concatenate([getattr(a, k), getattr(b, k)])[o] for k in ("p", "R", "cov", "n_markers")))


def overlap_curve(t0: np.ndarray, p0: np.ndarray, t1: np.ndarray, p1: np.ndarray, grid: np.ndarray, min_pairs: int = 10) -> np.ndarray:
    """The median distance between camera 0's positions and camera 1's shifted
    by each offset of ``grid`` (camera 1 at t sees what camera 0 sees at t + o),
    inf where fewer than ``min_pairs`` fall inside camera 0's span."""
    cost = np.full(len(grid), np.inf)
    for k, o in enumerate(grid):
        ts = t1 + o
        m = (ts > t0[0]) & (ts < t0[-1])
        if m.sum() < min_pairs:
            continue
        q = np.stack([np.interp(ts[m], t0, p0[:, j]) for j in range(3)], axis=1)
        cost[k] = float(np.median(np.linalg.norm(q - p1[m], axis=1)))
    return cost


def overlap_offset(c: ClockInputs, offsets: dict, cam: str, span_s: float = CAMERA_SPAN_S) -> tuple[float, float | None, str] | None:
    """A camera too rarely seen with two markers to time by rotation, timed by
    its positions (every pose, ambiguous ones included: IPPE's flip hardly
    moves them) overlaid on a timed camera's two-marker positions, over
    +-``span_s`` at 10 ms then 1 ms: (session offset, margin to the next
    minimum, the reference camera), or None without a usable overlap."""
    cp = _all_poses(c, cam)
    if len(cp.t) < MIN_POSES:
        return None
    best = None
    for ref, e in offsets["cameras"].items():
        if e.get("clock_offset_s") is None:
            continue
        rp = c.cameras[ref]
        m = rp.n_markers >= 2
        if m.sum() < MIN_RATE_FRAMES:
            continue
        t0, p0 = rp.t[m] + e["clock_offset_s"], rp.p[m]  # the reference on the session clock
        grid = np.arange(-span_s, span_s + 0.005, 0.01)  # o_cam
        cost = overlap_curve(t0, p0, cp.t, cp.p, grid)
        mins = local_minima(grid, cost, k=2, separation_s=0.2)
        if not mins:
            continue
        fine = mins[0][0] + np.arange(-0.015, 0.0151, 0.001)
        fc = overlap_curve(t0, p0, cp.t, cp.p, fine)
        o = float(fine[int(np.argmin(fc))])
        margin = _margin(mins[0][1], mins[1][1] if len(mins) > 1 else None)
        if best is None or float(fc.min()) < best[3]:
            best = (o, margin, ref, float(fc.min()))
    return None if best is None else best[:3]


def estimate_offsets(c: ClockInputs) -> dict:
    """Every clock offset before the attitude refinement (the
    ``time_offsets.json`` layout, gravity aside), with each clock's margin to
    its runner-up, the cross-checks, and ``warnings``."""
    R_ic = c.T_imu_cam[:3, :3]
    warnings: list[str] = []
    imu_entry: dict = {"nominal_s": c.nominal_imu_s, "checks": []}
    v = video_imu_offset(c.imu, *c.video, R_ic, c.nominal_imu_s) if c.video is not None else None
    storage_rot = None
    if c.storage is not None and len(c.storage[0]) >= MIN_RATE_FRAMES:
        ta, tb, w = pose_rates(c.storage[0], c.storage[1], R_ic)
        if len(ta) >= 20:
            storage_rot = estimate_time_offset(c.imu.t, c.imu.gyro, ta, tb, w, center=c.nominal_imu_s)
    if v is not None and v["estimate"].std_s < MAX_IMU_OFFSET_STD_S:
        e = v["estimate"]
        o_imu, std = e.offset_s, e.std_s
        imu_entry.update(method="on-board video rotation vs gyro", margin=v["margin"], n_rates=e.n,
                         candidates_s=v["candidates"])
        if v["margin"] is not None and v["margin"] < AMBIGUOUS_MARGIN:
            warnings.append(f"imu: the video's rotation fits the gyro almost as well at {v['candidates'][1] * 1e3:.1f} ms "
                            f"as at {o_imu * 1e3:.1f} ms (margin {v['margin']:.2f})")
        if storage_rot is not None:
            imu_entry["checks"].append(_check("imu: storage marker rotation vs gyro", storage_rot.offset_s, storage_rot.std_s,
                                              o_imu, warnings))
    elif storage_rot is not None and storage_rot.std_s < MAX_IMU_OFFSET_STD_S:
        o_imu, std = storage_rot.offset_s, storage_rot.std_s
        imu_entry.update(method="storage marker rotation vs gyro (no usable video rotation: run 'agrumi segment' again)")
        warnings.append("imu: timed from the storage marker alone, which locks onto wrong minima on repeated motion; "
                        "run 'agrumi segment' again to time it against the video")
    else:
        o_imu, std = c.nominal_imu_s, None
        imu_entry.update(method="session.yaml's value (no video rotation or storage-marker views: run 'agrumi segment' first)")
        warnings.append("imu: its offset to the video is session.yaml's value, not measured (run 'agrumi segment' first)")
    imu_entry.update(time_offset_s=o_imu, std_s=std)
    offsets = {"imu": imu_entry, "cameras": {}, "warnings": warnings}
    pending = []
    for cam in c.cameras:
        r = camera_offset(c.imu, c.cameras[cam], R_ic, center=o_imu)
        if "dropped" in r:
            pending.append((cam, r["dropped"]))
            continue
        d = r["estimate"]
        sd = float(np.hypot(d.std_s, std)) if std is not None else None
        offsets["cameras"][cam] = {"clock_offset_s": d.offset_s - o_imu, "std_s": sd, "relative_to_imu_s": d.offset_s,
                                   "relative_std_s": d.std_s, "n_rates": d.n, "rms_rad_s": d.rms_rad_s, "margin": r["margin"],
                                   "candidates": [{"relative_to_imu_s": o, "attitude_score": s} for o, s in r["candidates"]],
                                   "rates_from": r["rates_from"], "checks": []}
        if r["margin"] is not None and r["margin"] < AMBIGUOUS_MARGIN:
            warnings.append(f"{cam}: its clock fits the gyro almost as well at {r['candidates'][1][0] - o_imu:+.3f} s as at "
                            f"{d.offset_s - o_imu:+.3f} s (margin {r['margin']:.2f})")
    for cam, why in pending:
        r = overlap_offset(c, offsets, cam)
        if r is not None:
            o, margin, ref = r
            offsets["cameras"][cam] = {"clock_offset_s": o, "std_s": OVERLAP_STD_S, "relative_to_imu_s": o + o_imu,
                                       "relative_std_s": OVERLAP_STD_S, "margin": margin, "candidates": [],
                                       "method": f"positions overlaid on {ref}'s", "rates_from": None, "checks": []}
            if margin is not None and margin < AMBIGUOUS_MARGIN:
                warnings.append(f"{cam}: its positions overlay {ref}'s almost as well at another offset (margin {margin:.2f})")
            continue
        why += "; nor can its positions be overlaid on a timed camera's"
        offsets["cameras"][cam] = {"clock_offset_s": None, "std_s": None, "dropped": why + ", so its poses are not used"}
        warnings.append(f"{cam}: not used: {why}")
    return offsets


def _storage_checks(c: ClockInputs, offsets: dict, warnings: list[str]) -> None:
    """The storage marker's fixed place against each camera's session offset."""
    if c.storage is None or len(c.storage[0]) < MIN_RATE_FRAMES:
        return
    ts, _, x_cs = c.storage
    for cam, e in offsets["cameras"].items():
        if e.get("clock_offset_s") is None:
            continue
        cp, o = c.cameras[cam], e["clock_offset_s"]
        oc = storage_clock_offset(ts, x_cs, cp.t, cp.p, cp.R, (o - 0.2, o + 0.2))
        if oc is not None:
            e["checks"].append(_check(f"{cam}: storage marker's place", oc.offset_s, oc.std_s, o, warnings))


def _pair_checks(c: ClockInputs, offsets: dict, warnings: list[str]) -> None:
    """Two timed cameras that see the gripper at once: their positions must
    overlay at the relative offset their session offsets give."""
    # the positions of two-marker frames only: single-marker ones are noisy and
    # sometimes flipped, which moved this check 50 ms on a correct clock
    multi = {k: c.cameras[k].n_markers >= 2 for k in c.cameras}
    timed = [k for k, e in offsets["cameras"].items() if e.get("clock_offset_s") is not None and multi[k].sum() >= MIN_RATE_FRAMES]
    for i, a in enumerate(timed):
        for b in timed[i + 1:]:
            ma, mb = multi[a], multi[b]
            pa = CameraPoses(c.cameras[a].t[ma], c.cameras[a].p[ma], c.cameras[a].R[ma], c.cameras[a].cov[ma], c.cameras[a].n_markers[ma])
            pb = CameraPoses(c.cameras[b].t[mb], c.cameras[b].p[mb], c.cameras[b].R[mb], c.cameras[b].cov[mb], c.cameras[b].n_markers[mb])
            want = offsets["cameras"][b]["clock_offset_s"] - offsets["cameras"][a]["clock_offset_s"]
            # camera b at its time t sees what a sees at t + o: t + o_b = t_a + o_a
            o = relative_clock_offset(pa.t, pa.p, pb.t, pb.p, span_s=0.2, center=want)
            if o is not None:
                # a 1 ms grid on positions that move 1 m/s at most: a few ms is its resolution
                offsets["cameras"][b]["checks"].append(_check(f"{b} against {a}: positions", o, 0.002, want, warnings))


def smoothed_gyro_bias(imu: ImuSamples, meas: PoseMeasurements, T_imu_body: np.ndarray, noise: NoiseModel) -> np.ndarray:
    """The smoother's gyro bias at every IMU sample (IMU and poses on one clock).
    It follows the bias's drift, where the rates give one constant, and poses a
    few ms off in time hardly move it: their error, about omega times the
    shift, averages out."""
    f = fuse(imu, meas, meas.t, T_imu_body, noise, FusionOptions(smooth=True))
    return np.stack([np.interp(imu.t, meas.t, f.bias_gyro[:, j]) for j in range(3)], axis=1)


def refine_offset(attitude, t: np.ndarray, R: np.ndarray, cov: np.ndarray, R_imu_body: np.ndarray,
                  rates: OffsetEstimate) -> OffsetEstimate:
    """The rates' offset (IMU time - pose time) refined against the gyro's
    integrated attitude with every pose (``attitude_time_offset``); the
    rates' estimate stands when the refinement has too few poses or no
    minimum inside its span."""
    span = float(np.clip(3 * rates.std_s, REFINE_SPAN_S, 0.05))
    rot_var = np.trace(cov[:, 3:6, 3:6], axis1=1, axis2=2) / 3
    a = attitude_time_offset(attitude, t, R @ R_imu_body.T, rot_var, rates.offset_s, span_s=span,
                             window_s=REFINE_WINDOW_S)
    return rates if a is None else a


def measurements(cameras: dict[str, CameraPoses], offsets: dict) -> PoseMeasurements:
    """Every timed camera's poses on the session clock, in time order."""
    parts = []
    for k, (cam, c) in enumerate(sorted(cameras.items())):
        off = offsets["cameras"].get(cam, {}).get("clock_offset_s")
        if off is not None:  # a camera that could not be timed is left out
            parts.append((c.t + off, c.p, c.R, c.cov, np.full(len(c.t), k)))
    if not parts:
        raise InputError("marker poses: no camera could be timed against the IMU")
    t = np.concatenate([x[0] for x in parts])
    o = np.argsort(t, kind="stable")
    return PoseMeasurements(t[o], *(np.concatenate([x[i] for x in parts])[o] for i in range(1, 5)))


def refine_offsets(c: ClockInputs, offsets: dict) -> dict:
    """Each timed camera's offset refined against the gyro's attitude, with the
    smoother's gyro bias from a first pass on the rates' offsets. On the
    occlusion preset cam1, with few two-marker frames for rates, went from
    2.3 ms off to 0.2 ms off (docs/benchmarks.md)."""
    imu, o_imu = c.imu, offsets["imu"]["time_offset_s"]
    R_ic = c.T_imu_cam[:3, :3]
    on_session = ImuSamples(imu.t - o_imu, imu.gyro, imu.accel)
    bias = smoothed_gyro_bias(on_session, measurements(c.cameras, offsets), c.T_imu_cam, c.noise)
    attitude = gyro_attitude(imu.t, imu.gyro, bias)  # once, for every camera
    out = {**offsets, "cameras": {}}
    for cam, e in offsets["cameras"].items():
        if e.get("clock_offset_s") is None:
            out["cameras"][cam] = e
            continue
        if "n_rates" not in e:  # timed by positions: the innovations refine it
            out["cameras"][cam] = e
            continue
        cp = c.cameras[cam]
        rates = OffsetEstimate(e["relative_to_imu_s"], e["relative_std_s"], e["n_rates"], e["rms_rad_s"])
        a = refine_offset(attitude, cp.t, cp.R, cp.cov, R_ic, rates)
        sd = offsets["imu"]["std_s"]
        keep = {k: e[k] for k in ("margin", "candidates", "rates_from", "checks")}
        out["cameras"][cam] = {
            "clock_offset_s": a.offset_s - o_imu, "std_s": float(np.hypot(a.std_s, sd)) if sd is not None else None,
            "relative_to_imu_s": a.offset_s, "relative_std_s": a.std_s,
            "method": "gyro attitude" if a is not rates else "rates (the attitude refinement found no minimum)",
            "n_poses": a.n if a is not rates else None, **keep,
            "rates": {"relative_to_imu_s": e["relative_to_imu_s"], "relative_std_s": e["relative_std_s"],
                      "n_rates": e["n_rates"], "rms_rad_s": e["rms_rad_s"]}}
    return out


def clock_offsets(c: ClockInputs) -> dict:
    """Every clock offset: the searches and cross-checks, then each camera
    refined against the gyro's attitude."""
    offsets = estimate_offsets(c)
    if not any(e.get("clock_offset_s") is not None for e in offsets["cameras"].values()):
        raise InputError("marker poses: no camera can be timed against the IMU: "
                         + "; ".join(f"{k}: {e['dropped']}" for k, e in offsets["cameras"].items()))
    out = innovation_offsets(c, refine_offsets(c, offsets))
    # the cross-checks against the final offsets
    _storage_checks(c, out, out["warnings"])
    _pair_checks(c, out, out["warnings"])
    return out



#: the innovation search: half-width (s, at least), step (s), cap on one pose's NIS
INNOVATION_SPAN_S, INNOVATION_STEP_S, NIS_CAP = 0.008, 0.001, 50.0


def innovation_cost(c: ClockInputs, offsets: dict) -> float:
    """The forward filter's normalised innovations over every pose (each capped
    at NIS_CAP, so a flipped pose weighs no more than a few bad ones): how
    well the IMU predicts each pose from the ones before it, the filter's
    own measure of fit. A camera whose clock is delta off makes every pose
    it gives while the hand moves arrive where the IMU says the camera is
    not; the smoother's residuals hide that, as the trajectory leans
    towards the poses."""
    imu, o_imu = c.imu, offsets["imu"]["time_offset_s"]
    meas = measurements({k: _all_poses(c, k) for k in c.cameras}, offsets)
    f = fuse(ImuSamples(imu.t - o_imu, imu.gyro, imu.accel), meas, meas.t[:1], c.T_imu_cam, c.noise,
             FusionOptions(smooth=False))
    n = f.nis[np.isfinite(f.nis)]
    return float(np.sum(np.minimum(n, NIS_CAP)))


def innovation_search(c: ClockInputs, offsets: dict, cam: str, o0: float, span_s: float) -> tuple[float, float | None, float, bool]:
    """``cam``'s session offset where ``innovation_cost`` is least over
    ``o0`` +- ``span_s`` at INNOVATION_STEP_S, by a parabola: (offset, its
    standard deviation from the curvature as for a chi-square, var = 2 /
    cost'', or None without a minimum, the least cost, whether the minimum is
    inside the span)."""
    cams = dict(offsets["cameras"])
    e = cams[cam]
    grid = o0 + np.arange(-span_s, span_s + INNOVATION_STEP_S / 2, INNOVATION_STEP_S)
    cost = []
    for o in grid:
        cams[cam] = {**e, "clock_offset_s": float(o)}
        cost.append(innovation_cost(c, {"imu": offsets["imu"], "cameras": cams}))
    cost = np.array(cost)
    i = int(np.argmin(cost))
    k = int(np.clip(i, 1, len(grid) - 2))
    a, b, cc = cost[k - 1], cost[k], cost[k + 1]
    den = a - 2 * b + cc
    o = grid[k] + (0.5 * INNOVATION_STEP_S * (a - cc) / den if den > 0 else 0.0)
    std = float(np.sqrt(2.0 / (den / INNOVATION_STEP_S ** 2))) if den > 0 else None
    return float(o), std, float(cost[i]), bool(0 < i < len(grid) - 1)


#: a runner-up whose innovations are worse by less than this (a chi-square
#: difference: 5 sigmas) leaves a clock ambiguous
DECISIVE_CHI2 = 25.0
#: two innovation minima closer than this are one
SAME_MINIMUM_S = 0.005


def _with_offset(e: dict, o: float, o_imu: float) -> dict:
    return {**e, "clock_offset_s": float(o), "relative_to_imu_s": float(o) + o_imu}


def innovation_offsets(c: ClockInputs, offsets: dict, rounds: int = 2) -> dict:
    """Each camera's offset where the forward filter's innovations are least
    (``innovation_search`` over its estimate +- max(3 sigma,
    INNOVATION_SPAN_S)); the cameras in turn, ``rounds`` times, as each one's
    clock moves the others' fit. A camera whose gyro-attitude choice was
    ambiguous has its runners-up searched too, and the one with the least
    innovations is kept; the chi-square gap to the next is its margin."""
    o_imu = offsets["imu"]["time_offset_s"]
    cams = {k: dict(e) for k, e in offsets["cameras"].items()}
    timed = sorted(k for k, e in cams.items() if e.get("clock_offset_s") is not None)
    found: dict = {}
    # the least certain clock first: searched first against the best-timed
    # ones, it cannot drag them (from 15 ms off it pulled a good one 4 ms)
    timed = sorted(timed, key=lambda k: -(cams[k].get("relative_std_s") or 0.0))
    for r in range(rounds):
        for cam in timed:
            e = cams[cam]
            span = max(3 * (e.get("relative_std_s") or 0.0), INNOVATION_SPAN_S)
            cur = {"imu": offsets["imu"], "cameras": cams}
            o, std, cost, inside = innovation_search(c, cur, cam, e["clock_offset_s"], span)
            gap, decided = None, False
            if r == 0 and e.get("margin") is not None and e["margin"] < AMBIGUOUS_MARGIN:
                # the runners-up the attitude could not rule out
                best_att = e["candidates"][0]["attitude_score"]
                found_all = [(o, std, cost, inside)]
                for cand in e["candidates"][1:]:
                    if cand["attitude_score"] < AMBIGUOUS_MARGIN * best_att:
                        oa = cand["relative_to_imu_s"] - o_imu
                        found_all.append(innovation_search(c, cur, cam, oa, INNOVATION_SPAN_S))
                found_all.sort(key=lambda a: a[2])
                o, std, cost, inside = found_all[0]
                # runners-up that end in the same minimum are the same answer
                # (two candidates 8 ms apart, one clock: quick seed 105)
                other = [a for a in found_all[1:] if abs(a[0] - o) > SAME_MINIMUM_S]
                gap, decided = (other[0][2] - cost if other else None), True
            cams[cam] = _with_offset(e, o, o_imu)
            prev = found.get(cam, {})
            found[cam] = {"std_s": std, "minimum_inside_span": inside, "cost": cost,
                          "runner_up_chi2_gap": gap if r == 0 else prev.get("runner_up_chi2_gap"),
                          "runners_up_searched": decided if r == 0 else prev.get("runners_up_searched", False)}
    sd_imu = offsets["imu"]["std_s"]
    warnings = list(offsets["warnings"])
    for cam, f in found.items():
        e = cams[cam]
        e["innovations"] = {**f, "attitude_relative_to_imu_s": offsets["cameras"][cam]["relative_to_imu_s"]}
        if f["std_s"] is not None:
            e["method"] = "forward filter's innovations (IMU and every camera)"
            e["relative_std_s"] = f["std_s"]
            e["std_s"] = float(np.hypot(f["std_s"], sd_imu)) if sd_imu is not None else None
        gap = f["runner_up_chi2_gap"]
        if f["runners_up_searched"]:
            # the innovations decided what the attitude could not: the warning
            # stands only if they could not either
            warnings = [w for w in warnings if not w.startswith(f"{cam}: its clock fits the gyro almost as well")]
            if gap is not None and gap < DECISIVE_CHI2:
                warnings.append(f"{cam}: its clock is ambiguous: another offset fits the IMU and the other cameras almost "
                                f"as well (innovation chi-square gap {gap:.1f} < {DECISIVE_CHI2:g})")
        if not f["minimum_inside_span"]:
            warnings.append(f"{cam}: the innovations' minimum is at the edge of the search: its clock may be off")
    return {**offsets, "cameras": cams, "warnings": warnings}
