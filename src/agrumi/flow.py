"""The on-board camera's rotation from frame to frame, from tracked image
features: what ties the IMU's clock to the video's.

The storage marker is seen in a fifth of the frames at best, and mostly while
the gripper is slow over the crate, so it times the IMU poorly (on repeated
harvesting motion it locked 140 ms off). The scene itself is seen in every
frame: Lucas-Kanade tracks of corners on a small copy of each frame, turned
into bearing vectors through the fisheye model, give the rotation between
consecutive frames by a robust Kabsch fit, as gyroflow syncs a GoPro's gyro.
Translation leaks in (the camera sits 4.5 cm off the twist axis, 0.3-1 m
from the foliage: ~1 rad/s of apparent rotation in an 8 rad/s twist), but it
moves with the rotation, so the offset that matches the gyro is unchanged.

Images in, arrays out: no file I/O.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

#: features are tracked on a copy this wide (px): 320 px left the IMU's offset
#: 0.9 ms off on a quick session, 480 px 0.3 ms
TRACK_WIDTH = 480
#: bearings further than this from the optical axis are not tracked (deg): the
#: image circle's edge is dark and most distorted
MAX_OFF_AXIS_DEG = 75.0
#: fewer tracks than this: detect new corners
MIN_TRACKS = 60
MAX_CORNERS = 120
#: a track that comes back further than this from where it started is dropped (px)
FB_MAX_PX = 0.5


def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The rotation M minimising sum w |b - M a|^2 over unit vectors (N,3)."""
    H = (a * w[:, None]).T @ b
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def robust_rotation(a: np.ndarray, b: np.ndarray, iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """R_prev_cur (the current camera frame in the previous one) from bearings
    ``a`` (previous frame) and ``b`` (current frame) of the same static points,
    b = R^T a; tracks on moving things (the fingers, an apple) are left out by
    a 3-robust-sigma cut. Returns the rotation and the inlier mask."""
    w = np.ones(len(a))
    for _ in range(iterations):
        M = kabsch(a, b, w)
        r = np.linalg.norm(b - a @ M.T, axis=1)
        w = (r < 3 * max(1.4826 * np.median(r), 1e-4)).astype(float)
    return M.T, w > 0


def box_corners(box: np.ndarray) -> np.ndarray:
    """The 8 corners (8,3) of an axis-aligned box [[x0, y0, z0], [x1, y1, z1]]."""
    (x0, y0, z0), (x1, y1, z1) = box
    return np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], float)


def gripper_box(tcp_m: np.ndarray, max_width_m: float, max_fruit_m: float) -> np.ndarray:
    """The box (camera frame, m) that holds the fingers and a held fruit: from
    beside the lens to past the TCP, as wide as the open jaw, from the optical
    axis down to below the fruit."""
    x, y, z = np.asarray(tcp_m, float)
    half = max_width_m / 2 + 0.02
    return np.array([[x - half, min(0.0, y) - 0.01, 0.03], [x + half, y + max_fruit_m / 2 + 0.02, z + max_fruit_m / 2 + 0.03]])


class RotationTracker:
    """Feed it consecutive grey frames; each call gives the rotation vector
    (rad, camera frame) from the previous frame to this one, and the number of
    inlier tracks, or NaNs for the first frame or too few tracks."""

    def __init__(self, camera, mask: np.ndarray | None = None, fixed_box: np.ndarray | None = None) -> None:
        self.camera, self.scale = camera, TRACK_WIDTH / camera.width
        h, w = int(round(camera.height * self.scale)), TRACK_WIDTH
        yy, xx = np.mgrid[0:h, 0:w]
        b, inside = camera.unproject(np.stack([xx.ravel(), yy.ravel()], 1) / self.scale)
        ok = inside & (b[:, 2] > np.cos(np.radians(MAX_OFF_AXIS_DEG)))
        self.mask = np.where(ok.reshape(h, w), 255, 0).astype(np.uint8)
        if mask is not None:  # the gripper housing: 255 = ignore
            self.mask[cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST) > 0] = 0
        if fixed_box is not None:
            # What moves with the camera (the fingers and a held apple) has no
            # flow: with corners on it the fit read a twist 20-25 % slow after
            # each fresh detection, late on the falling edge, which put the
            # IMU's offset 3-5 ms off. Its box, in the camera frame, is masked.
            hull, _ = camera.project(box_corners(fixed_box))
            cv2.fillConvexPoly(self.mask, cv2.convexHull(np.round(hull * self.scale).astype(np.int32)), 0)
        self.prev, self.pts, self.last_R = None, None, np.eye(3)

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        g = cv2.resize(gray, (self.mask.shape[1], self.mask.shape[0]), interpolation=cv2.INTER_AREA)
        out = np.full(4, np.nan)
        if self.prev is not None and self.pts is not None and len(self.pts) >= 8:
            p0 = self.pts.reshape(-1, 2)
            a, _ = self.camera.unproject(p0 / self.scale)
            # Start each track where the last rotation would take it: in an
            # 8 rad/s twist a corner moves 15 px a frame, and LK started at zero
            # motion stops short, more so as the twist speeds up, which put the
            # IMU's offset 3-4 ms late.
            guess, _ = self.camera.project(a @ self.last_R)
            guess = (guess * self.scale).astype(np.float32).reshape(-1, 1, 2)
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
            p1, st, _ = cv2.calcOpticalFlowPyrLK(self.prev, g, self.pts, guess, winSize=(21, 21), maxLevel=3, flags=flags)
            # and back again: a track that does not return to its start slipped
            back, st2, _ = cv2.calcOpticalFlowPyrLK(g, self.prev, p1, self.pts.copy(), winSize=(21, 21), maxLevel=3, flags=flags)
            ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - self.pts).reshape(-1, 2), axis=1) < FB_MAX_PX)
            p0, p1 = p0[ok], p1[ok].reshape(-1, 2)
            self.pts = p1.reshape(-1, 1, 2)
            if len(p0) >= 8:
                a, _ = self.camera.unproject(p0 / self.scale)
                b, _ = self.camera.unproject(p1 / self.scale)
                R, inl = robust_rotation(a, b)
                out = np.r_[Rotation.from_matrix(R).as_rotvec(), inl.sum()]
                self.pts = self.pts[inl]  # tracks on the fingers or a held apple are dropped
                self.last_R = R
            else:
                self.last_R = np.eye(3)
        else:
            self.last_R = np.eye(3)
        if self.pts is None or len(self.pts) < MIN_TRACKS:
            new = cv2.goodFeaturesToTrack(g, MAX_CORNERS, 0.01, 8, mask=self.mask)
            if new is not None:
                self.pts = new if self.pts is None or not len(self.pts) else np.concatenate([self.pts, new])
        self.prev = g
        return out
