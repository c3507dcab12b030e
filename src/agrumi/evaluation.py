"""Accuracy against ground truth (pure numpy: arrays in, arrays out)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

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


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """The similarity (R, t, s) minimising sum |dst - (s R src + t)|^2 over
    point pairs (N,3) (Umeyama 1991); s = 1 unless ``with_scale`` (SE(3) vs Sim(3))."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1  # a reflection is not a rotation
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / np.mean(np.sum(xs ** 2, axis=1))) if with_scale else 1.0
    return R, mu_d - s * R @ mu_s, s


def aligned_errors(p: np.ndarray, R: np.ndarray, p_true: np.ndarray, R_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (deg) errors after the SE(3) alignment of the
    estimated positions onto the true ones (evo's ``--align``)."""
    Ra, ta, _ = umeyama(p, p_true)
    ep, er, _ = pose_errors(p @ Ra.T + ta, Ra @ R, p_true, R_true)
    return ep, er
