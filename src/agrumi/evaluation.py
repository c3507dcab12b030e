"""Accuracy against ground truth (pure numpy: arrays in, arrays out)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .errors import InputError
from .geometry import rotation_angle_deg


def rig_errors(est: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    """{camera: (position error m, rotation error deg)} of T_world_cam."""
    return {n: (float(np.linalg.norm(est[n][:3, 3] - truth[n][:3, 3])), float(rotation_angle_deg(est[n][:3, :3], truth[n][:3, :3])))
            for n in truth if n in est}


def interpolate_poses(t_query: np.ndarray, t: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses of a trajectory at ``t_query`` (linear in position, slerp in rotation):
    positions (M,3), rotations (M,3,3) and a mask of queries inside the trajectory's span."""
    inside = (t_query >= t[0]) & (t_query <= t[-1])
    tq = np.clip(t_query, t[0], t[-1])
    p = np.stack([np.interp(tq, t, xyz[:, k]) for k in range(3)], axis=1)
    R = Slerp(t, Rotation.from_quat(quat_xyzw))(tq).as_matrix()
    return p, R, inside


def pose_errors(p: np.ndarray, R: np.ndarray, p_true: np.ndarray, R_true: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position error (m), rotation error (deg) and the 6-vector error
    [p - p_true, log(R R_true^T)] (world-frame rotation, as marker_poses.csv's covariance)."""
    ep = np.linalg.norm(p - p_true, axis=1)
    er = rotation_angle_deg(R_true, R)
    e6 = np.concatenate([p - p_true, Rotation.from_matrix(R @ np.swapaxes(R_true, -1, -2)).as_rotvec()], axis=1)
    return ep, er, e6


def trajectory_errors(t_query: np.ndarray, T_est: np.ndarray, t: np.ndarray, xyz: np.ndarray,
                      quat_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``pose_errors`` of estimated poses T_est (M,4,4) at ``t_query`` against a
    trajectory, for the queries inside its span only, and the mask of those."""
    p, R, inside = interpolate_poses(t_query, t, xyz, quat_xyzw)
    ep, er, e6 = pose_errors(T_est[:, :3, 3], T_est[:, :3, :3], p, R)
    return ep[inside], er[inside], e6[inside], inside


def nees(e6: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared per sample."""
    return np.einsum("ni,nij,nj->n", e6, np.linalg.inv(cov), e6)


def nees_bounds(n: int, dof: int = 6, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided chi-square bounds of the average NEES of ``n`` independent samples."""
    from scipy.stats import chi2

    a = (1 - confidence) / 2
    return float(chi2.ppf(a, dof * n) / n), float(chi2.ppf(1 - a, dof * n) / n)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False,
            weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """The similarity (R, t, s) minimising sum w |dst - (s R src + t)|^2 over
    point pairs (N,3) (Umeyama 1991); s = 1 unless ``with_scale`` (SE(3) vs
    Sim(3)); equal weights unless ``weights`` (N,)."""
    w = np.full(len(src), 1.0 / len(src)) if weights is None else np.asarray(weights, float) / np.sum(weights)
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd((xd * w[:, None]).T @ xs)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1  # a reflection is not a rotation
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / (w @ np.sum(xs ** 2, axis=1))) if with_scale else 1.0
    return R, mu_d - s * R @ mu_s, s


# -- trajectory metrics (agrumi evaluate / ape), evo's definitions ---------------------------
def associate(t_ref: np.ndarray, t_est: np.ndarray, max_diff: float = 0.01, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i_ref, i_est) of nearest timestamps within ``max_diff``,
    with ``offset`` added to the estimate's times. As evo's
    ``associate_trajectories``: each pose of the shorter trajectory takes the
    nearest pose of the longer one (ties to the earlier), so the figures agree."""
    est_longer = len(t_est) > len(t_ref)
    base, other = (t_ref, t_est + offset) if est_longer else (t_est + offset, t_ref)
    if np.any(np.diff(other) < 0):
        raise InputError("associate: timestamps must not go backwards")
    k = np.clip(np.searchsorted(other, base, side="right"), 0, len(other) - 1)
    ub = other[k] - base
    lb = np.where(k > 0, base - other[np.maximum(k - 1, 0)], np.inf)
    use_ub = (ub <= max_diff) & (ub < lb)
    use_lb = ~use_ub & (lb <= max_diff) & (lb <= ub)
    inside = (base >= other[0] - max_diff) & (base <= other[-1] + max_diff)
    keep = (use_ub | use_lb) & inside
    i_base = np.flatnonzero(keep)
    i_other = np.where(use_ub, k, k - 1)[keep]
    return (i_base, i_other) if est_longer else (i_other, i_base)


def error_stats(e: np.ndarray) -> dict[str, float]:
    """evo's statistics of an error vector."""
    e = np.asarray(e, float)
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": float(np.sum(e ** 2)),
            "n": int(len(e))}


def align(p_est: np.ndarray, p_ref: np.ndarray, method: str = "se3") -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) that map the estimate onto the reference: ``se3``, ``sim3``
    (monocular SLAM's unknown scale) or ``none``."""
    if method == "none":
        return np.eye(3), np.zeros(3), 1.0
    if method not in ("se3", "sim3"):
        raise InputError(f"--align: '{method}' is not one of se3, sim3, none")
    return umeyama(p_est, p_ref, with_scale=method == "sim3")


def ape(p_ref: np.ndarray, R_ref: np.ndarray, p_est: np.ndarray, R_est: np.ndarray, alignment: str = "se3") -> dict:
    """Absolute pose error of associated poses after the alignment: per-pose
    translation error (m) and rotation angle (deg) of T_ref^-1 T_est, with
    their statistics and the alignment used."""
    Ra, ta, s = align(p_est, p_ref, alignment)
    p = s * p_est @ Ra.T + ta
    R = Ra @ R_est
    et = np.linalg.norm(p - p_ref, axis=1)
    er = rotation_angle_deg(R_ref, R)
    return {"translation_m": et, "rotation_deg": er, "stats_translation_m": error_stats(et),
            "stats_rotation_deg": error_stats(er), "alignment": {"R": Ra, "t": ta, "scale": s, "method": alignment},
            "p_aligned": p, "R_aligned": R}


def rpe(t: np.ndarray, p_ref: np.ndarray, R_ref: np.ndarray, p_est: np.ndarray, R_est: np.ndarray,
        delta_s: float = 1.0, tol_s: float = 0.05) -> dict:
    """Relative pose error over ``delta_s``: for every pose i, the pose j
    nearest to t_i + delta_s (within ``tol_s``); the translation (m) and angle
    (deg) of (T_ref,i^-1 T_ref,j)^-1 (T_est,i^-1 T_est,j). No alignment needed."""
    j = np.clip(np.searchsorted(t, t + delta_s), 1, len(t) - 1)
    j = np.where(np.abs(t[j - 1] - t - delta_s) < np.abs(t[j] - t - delta_s), j - 1, j)
    ok = (np.abs(t[j] - t - delta_s) <= tol_s) & (j > np.arange(len(t)))
    i, j = np.flatnonzero(ok), j[ok]
    if len(i) == 0:
        raise InputError(f"rpe: no pose pairs {delta_s:g} s apart (within {tol_s:g} s)")

    def rel(p, R):
        Rt = np.swapaxes(R[i], 1, 2)
        return np.einsum("nij,nj->ni", Rt, p[j] - p[i]), Rt @ R[j]

    dp_r, dR_r = rel(p_ref, R_ref)
    dp_e, dR_e = rel(p_est, R_est)
    E_R = np.swapaxes(dR_r, 1, 2) @ dR_e
    E_t = np.einsum("nji,nj->ni", dR_r, dp_e - dp_r)
    et, er = np.linalg.norm(E_t, axis=1), np.degrees(Rotation.from_matrix(E_R).magnitude())
    return {"t": t[i], "translation_m": et, "rotation_deg": er, "stats_translation_m": error_stats(et),
            "stats_rotation_deg": error_stats(er)}


def angular_speed(t: np.ndarray, R: np.ndarray, rate_hz: float = 100.0, window_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The angular speed (rad/s) of a rotation track on a uniform grid, from
    rotations ``window_s`` apart (a longer window averages the pose noise down)."""
    tg = np.arange(t[0], t[-1], 1.0 / rate_hz)
    Rg = Slerp(t, Rotation.from_matrix(R))(tg)
    lag = max(1, int(round(window_s * rate_hz)))
    w = (Rg[:-lag].inv() * Rg[lag:]).magnitude() / (lag / rate_hz)
    return tg[:-lag] + 0.5 * lag / rate_hz, w


def estimate_offset(t_ref: np.ndarray, R_ref: np.ndarray, t_est: np.ndarray, R_est: np.ndarray,
                    max_offset_s: float = 2.0, rate_hz: float = 100.0) -> float:
    """The offset o with t_ref = t_est + o, by correlating the two angular speeds
    (frame independent, so no alignment is needed first): over +-``max_offset_s``
    on the grid step, then on 0.5 ms steps around the peak, and a parabola."""
    ta, wa = angular_speed(t_ref, R_ref, rate_hz)
    tb, wb = angular_speed(t_est, R_est, rate_hz)

    def score(o: float) -> float:
        wb_at = np.interp(ta, tb + o, wb, left=np.nan, right=np.nan)
        m = np.isfinite(wb_at)
        if m.sum() < 0.2 * len(ta):
            return -np.inf
        a, b = wa[m] - wa[m].mean(), wb_at[m] - wb_at[m].mean()
        return float(a @ b / np.sqrt((a @ a) * (b @ b) + 1e-300))

    step = 1.0 / rate_hz
    coarse = np.arange(-max_offset_s, max_offset_s + step / 2, step)
    sc = np.array([score(o) for o in coarse])
    if not np.isfinite(sc).any():
        raise InputError("time offset: the trajectories do not overlap enough in time to correlate")
    fine = coarse[int(np.argmax(sc))] + np.arange(-1.5 * step, 1.5 * step + 1e-9, 5e-4)
    sf = np.array([score(o) for o in fine])
    k = int(np.argmax(sf))
    if 0 < k < len(fine) - 1 and np.all(np.isfinite(sf[k - 1:k + 2])):
        y0, y1, y2 = sf[k - 1:k + 2]
        d = y0 - 2 * y1 + y2
        if d < 0:
            return float(fine[k] + 0.5 * (y0 - y2) / d * 5e-4)
    return float(fine[k])


def estimate_hand_eye(p_ref: np.ndarray, R_ref: np.ndarray, p_est: np.ndarray, R_est: np.ndarray, step: int = 10) -> np.ndarray:
    """T_body_cam (4x4): the estimated frame (the camera) in the reference's
    rigid body (the mocap markers), from associated poses whose worlds differ
    (AX = XB; OpenCV's Park-Martin solver on every ``step``-th pose pair)."""
    import cv2

    k = np.arange(0, len(p_ref), step)
    if len(k) < 3:
        raise InputError(f"hand-eye: {len(k)} pose pairs; at least 3 that rotate about different axes are needed")
    # cv2's terms: gripper2base = the body in the mocap world; target2cam = the estimate's world in the camera
    R_tc = np.swapaxes(R_est[k], 1, 2)
    t_tc = -np.einsum("nij,nj->ni", R_tc, p_est[k])
    R, t = cv2.calibrateHandEye(list(R_ref[k]), list(p_ref[k].reshape(-1, 3, 1)), list(R_tc), list(t_tc.reshape(-1, 3, 1)),
                                method=cv2.CALIB_HAND_EYE_PARK)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel()
    return T
