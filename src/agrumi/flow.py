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

#: features are tracked on a copy this wide (px): 320 px left the IMU's offset
#: 0.9 ms off on a quick session, 480 px 0.3 ms
TRACK_WIDTH = 480
#: bearings further than this from the optical axis are not tracked (deg): the
#: image circle's edge is dark and most distorted
MAX_OFF_AXIS_DEG = 75.0
#: fewer tracks than this: detect new corners. LK's cost is per track and is
#: most of segment's per-frame work, but with 40 (20) instead of 120 (60) the
#: video's lag behind the trajectory on the quick test session rose from
#: under 4 ms to 4.2 (tests/test_verdict.py), and the IMU's offset from the
#: video came out 0.17-0.81 ms off on four sessions against 0.22-0.58 ms: the
#: accuracy was kept, at 5.2 ms a frame instead of 2.8
MIN_TRACKS = 60
MAX_CORNERS = 120
#: a track that comes back further than this from where it started is dropped (px)
FB_MAX_PX = 0.5


def kabsch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The rotation M minimising sum w |b - M a|^2 over unit vectors (N,3)."""
    H = (a * w[:, None]).T @ b
    U, _, Vt = np.linalg.svd(H)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # a reflection: flip the least axis (no np.diag: this runs 4 times a frame)
        Vt = Vt * np.array([[1.0], [1.0], [-1.0]])
    return Vt.T @ U.T


def robust_rotation(a: np.ndarray, b: np.ndarray, iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """R_prev_cur (the current camera frame in the previous one) from bearings
    ``a`` (previous frame) and ``b`` (current frame) of the same static points,
    b = R^T a; tracks on moving things (the fingers, an apple) are left out by
    a 3-robust-sigma cut. Returns the rotation and the inlier mask."""
    w = np.ones(len(a))
    for _ in range(iterations):
        M = kabsch(a, b, w)
        e = b - a @ M.T
        r = np.sqrt(np.einsum("ij,ij->i", e, e))
        w = (r < 3 * max(1.4826 * float(np.median(r)), 1e-4)).astype(float)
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
    inlier tracks, or NaNs for the first frame or too few tracks.

    ``restart=True`` (detection passes it at every keyframe, where a decoding
    range may begin): the tracks and the last rotation are dropped and begun
    again from this frame, so what follows does not depend on the frames
    before it, and the outputs are the same however the video is cut into
    ranges. The rotation into the restart frame itself comes from fresh
    corners on the previous frame, and so depends on that frame alone (the
    range before decodes it, see ``detection``)."""

    # What it costs (by hand: cProfile of one detection worker's range, paper
    # on-board video 960x720, one core, 2026-12-24): per frame 4.6 ms
    # decoding, 2.1 ms calcOpticalFlowPyrLK and 0.9 ms the rest of this
    # class, against 0.7 ms for the markers; this is what keeps agrumi
    # segment from decoding's speed (docs/benchmarks.md)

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
        # pts (N,1,2) float32 on the small image and their bearings (N,3), kept
        # together: each frame's bearings are the next frame's starting ones
        self.prev, self.pts, self.bearings, self.last_R = None, None, None, np.eye(3)

    def small(self, gray: np.ndarray) -> np.ndarray:
        return cv2.resize(gray, (self.mask.shape[1], self.mask.shape[0]), interpolation=cv2.INTER_AREA)

    def _bearings(self, pts: np.ndarray) -> np.ndarray:
        return self.camera.unproject(pts.reshape(-1, 2) / self.scale)[0]

    def _corners(self, g: np.ndarray):
        new = cv2.goodFeaturesToTrack(g, MAX_CORNERS, 0.01, 8, mask=self.mask)
        return (None, None) if new is None else (new, self._bearings(new))

    def _step(self, prev, g, pts, a, last_R):
        """Tracks ``pts`` (bearings ``a``) from ``prev`` to ``g``: (output, the
        surviving tracks, their bearings, the rotation or identity)."""
        out = np.full(4, np.nan)
        if pts is None or len(pts) < 8:
            return out, pts, a, np.eye(3)
        # Start each track where the last rotation would take it: in an
        # 8 rad/s twist a corner moves 15 px a frame, and LK started at zero
        # motion stops short, more so as the twist speeds up, which put the
        # IMU's offset 3-4 ms late.
        guess, _ = self.camera.project(a @ last_R)
        guess = (guess * self.scale).astype(np.float32).reshape(-1, 1, 2)
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, g, pts, guess, winSize=(21, 21), maxLevel=3, flags=flags)
        # and back again: a track that does not return to its start slipped
        back, st2, _ = cv2.calcOpticalFlowPyrLK(g, prev, p1, pts.copy(), winSize=(21, 21), maxLevel=3, flags=flags)
        ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - pts).reshape(-1, 2), axis=1) < FB_MAX_PX)
        a, p1 = a[ok], p1[ok]
        if len(p1) < 8:  # (unproject cannot take no points)
            return out, p1, self._bearings(p1) if len(p1) else np.zeros((0, 3)), np.eye(3)
        b = self._bearings(p1)
        R, inl = robust_rotation(a, b)
        # cv2.Rodrigues, not scipy's Rotation: the same vector, and workers
        # then do not import scipy (up to a second of start-up each on this machine)
        out = np.r_[cv2.Rodrigues(R)[0].ravel(), inl.sum()]
        return out, p1[inl], b[inl], R  # tracks on the fingers or a held apple are dropped

    def __call__(self, gray: np.ndarray, restart: bool = False) -> np.ndarray:
        g = self.small(gray)
        if restart:
            out = np.full(4, np.nan)
            if self.prev is not None:  # from fresh corners on the previous frame only
                out = self._step(self.prev, g, *self._corners(self.prev), self.last_R)[0]
            self.pts, self.bearings, self.last_R = None, None, np.eye(3)
        else:
            out, self.pts, self.bearings, self.last_R = self._step(self.prev, g, self.pts, self.bearings, self.last_R) \
                if self.prev is not None else (np.full(4, np.nan), None, None, np.eye(3))
        if self.pts is None or len(self.pts) < MIN_TRACKS:
            new, nb = self._corners(g)
            if new is not None:
                if self.pts is None or not len(self.pts):
                    self.pts, self.bearings = new, nb
                else:
                    self.pts, self.bearings = np.concatenate([self.pts, new]), np.concatenate([self.bearings, nb])
        self.prev = g
        return out
