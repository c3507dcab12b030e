"""Rigid-body transforms (pure numpy/scipy; no I/O).

Conventions (see docs/conventions.md):
- ``T_a_b`` is the 4x4 pose of frame b expressed in frame a: ``p_a = T_a_b @ p_b``.
- Quaternions are ``xyzw`` (scipy's and TUM's order), active rotations.
"""

from __future__ import annotations

import numpy as np

# scipy's Rotation is imported in the functions that use it: scipy.spatial
# takes 0.2 s to import, which every command paid at start-up through this module


def transform_from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a (3,3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def transform_from_pose(t_xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 transform from a translation (3,) and a unit quaternion xyzw (4,)."""
    from scipy.spatial.transform import Rotation

    return transform_from_rt(Rotation.from_quat(quat_xyzw).as_matrix(), np.asarray(t_xyz, float))


def pose_from_transform(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation (3,), quaternion xyzw (4,) with w >= 0) of a 4x4 transform."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return T[:3, 3].copy(), q


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack (..., 4, 4) of them)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    Ti[..., 3, 3] = 1.0
    return Ti


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points; returns (N, 3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """(3,3) cross-product matrix of a (3,) vector."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3,3) rotation of ``angle_rad`` about ``axis`` (normalised here)."""
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle_rad).as_matrix()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """T_parent_cam of an OpenCV optical frame (x right, y down, z forward) at ``eye``
    looking at ``target``, with image-up as close as possible to ``up``."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return transform_from_rt(np.stack([x, y, z], axis=1), eye)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle in degrees of R_a^T R_b for (3,3) or stacked (N,3,3) rotations."""
    Rd = np.swapaxes(R_a, -1, -2) @ R_b
    c = (np.trace(Rd, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def level_rotation(g_world: np.ndarray) -> np.ndarray:
    """R_L_W: the smallest rotation that takes the world's gravity to -z (a
    level frame, z up)."""
    from scipy.spatial.transform import Rotation

    R, _ = Rotation.align_vectors([[0.0, 0.0, -1.0]], [g_world / np.linalg.norm(g_world)])
    return R.as_matrix()
