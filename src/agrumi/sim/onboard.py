"""Rendering of the on-board GoPro-like fisheye camera.

Every frame is ray cast through the fisheye model (bearing vectors, valid past
90 deg) into the scene. Then, as a real camera would:
- motion blur: the world layer is averaged over the exposure along the true
  motion (a per-pixel warp from depth; the gripper, fixed to the camera, stays sharp);
- exposure: the brightness drifts as clouds and auto-exposure would, and the
  exposure time (hence the blur) grows as it darkens;
- sensor noise (read + shot), vignetting and the black beyond the image circle.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..camera import FisheyeCamera, canonical_to_pixels
from ..geometry import invert
from . import scene as sc
from .motion import Motion
from .raycast import Canvas, LazyRays, Rays, cast_quad, cast_sphere, quad_shade, sky


def brightness(t: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """Scene brightness factor over time: slow clouds and a faster flicker of shade."""
    return np.exp(0.18 * np.sin(2 * np.pi * t / 7.3 + phases[0]) + 0.10 * np.sin(2 * np.pi * t / 2.1 + phases[1]))


class OnboardRenderer:
    def __init__(self, cam: FisheyeCamera, scene: sc.Scene, motion: Motion, fps: float, seed: int,
                 finger_dropout: float = 0.0, storage_leaf: bool = False, lighting=None):
        self.cam, self.scene, self.motion, self.fps, self.seed = cam, scene, motion, fps, seed
        self.lighting = lighting  # session.Lighting (None: nominal)
        self.finger_dropout = finger_dropout
        self.storage_leaf = storage_leaf
        h, w = cam.height, cam.width
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        b, valid = cam.unproject(np.stack([xx.ravel(), yy.ravel()], 1))
        self.bearings = b.reshape(h, w, 3).astype(np.float32)
        self.planes = tuple(np.ascontiguousarray(self.bearings[..., i]) for i in range(3))
        rd = np.hypot((xx - cam.cx) / cam.fx, (yy - cam.cy) / cam.fy)
        rd_max = cam._distort(np.array([cam.theta_max]))[0]
        edge = np.clip((rd_max - rd) * cam.fx / 3.0, 0, 1)  # ~3 px soft edge of the image circle
        theta = np.arccos(np.clip(self.bearings[..., 2], -1, 1))
        vignette = (edge * (1 - 0.35 * (theta / cam.theta_max) ** 2)).astype(np.float32)
        self.vignette3 = cv2.merge([vignette, vignette, vignette])
        del valid
        # Bearings of 2x2 cell centres, for the coarse solve of big planes.
        cells = self.bearings.reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))
        self.cell_bearings = (cells / np.linalg.norm(cells, axis=2, keepdims=True)).astype(np.float32)
        self.half = self.bearings[::2, ::2].copy()
        # The gripper housing: static at the bottom of the image.
        self.housing = np.zeros((h, w), np.uint8)
        poly = canonical_to_pixels(sc.HOUSING_POLYGON, w, h)
        cv2.fillPoly(self.housing, [np.round(poly * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
        self.housing_mask = (self.housing >= 128).astype(np.uint8)
        self.housing_img = np.zeros((h, w, 3), np.uint8)
        self.housing_img[:] = (38, 38, 42)  # dark plastic
        rng = np.random.default_rng([seed, 101])
        self.phases = rng.uniform(0, 2 * np.pi, 2)
        self.exposure0 = rng.uniform(1 / 600, 1 / 400)
        if lighting is not None:
            # the GoPro's auto exposure takes out half of the session's light
            # (in log): a dull day gets longer exposures, hence more blur
            self.exposure0 /= np.sqrt(lighting.gain)
        # the scene's quads stand still: their outlines (in the scene frame) are made once, not every frame.
        # By hand (cProfile, 60 quick frames, 2026-12-24): the outlines and the quads' normals (now cached,
        # scene.Quad.normal) were 15 % of the frame; most of the rest is pixel work, cv2.remap a quarter of it
        self.world_quads = [(q, quad_shade(q), q.name in ("wall", "ground"), self._outline(q))
                            for q in scene.quads + scene.tag_quads]

    # -- geometry helpers -------------------------------------------------------------
    def _window(self, pts_cam: np.ndarray, margin: int = 3) -> tuple[int, int, int, int] | None:
        """Pixel window holding the projection of the points (None: not in view);
        the whole image when some point lies outside the model's field of view."""
        uv, ok = self.cam.project(pts_cam)
        if not ok.any():
            return None
        if not ok.all():
            # Out-of-view points stand in at the edge of the field of view, in
            # their own direction: the window then still holds the visible part.
            r = np.hypot(pts_cam[:, 0], pts_cam[:, 1])
            th = np.full(len(r), self.cam.theta_max)
            clamped = np.stack([pts_cam[:, 0] / np.maximum(r, 1e-12) * np.sin(th), pts_cam[:, 1] / np.maximum(r, 1e-12) * np.sin(th), np.cos(th)], 1)
            uv = np.where(ok[:, None], uv, self.cam.project(clamped)[0])
            margin += 6
        x0, y0 = np.floor(uv.min(0)).astype(int) - margin
        x1, y1 = np.ceil(uv.max(0)).astype(int) + margin
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.cam.width), min(y1, self.cam.height)
        if x0 >= x1 or y0 >= y1:
            return None
        return (y0, y1, x0, x1)

    @staticmethod
    def _outline(q: sc.Quad, n: int = 16) -> np.ndarray:
        c = q.corners()
        s = np.linspace(0, 1, n, endpoint=False)[:, None]
        return np.concatenate([c[i] + s * (c[(i + 1) % 4] - c[i]) for i in range(4)])

    # -- one frame ----------------------------------------------------------------------
    def apple_states(self, t: float) -> list[tuple[sc.Sphere, str]]:
        out = []
        for task in self.motion.tasks:
            a = self.scene.apples[task.apple]
            if t < task.contact_time:
                out.append((a, "tree"))
            elif t < task.open_time:
                out.append((a, "gripper"))
            else:
                c = np.array([*self.scene.box_center, self.scene.box_top_z - 0.2]) + np.array([0.04 * task.index - 0.04, 0.0, 0.0])
                out.append((sc.Sphere(c, a.radius, a.color), "crate"))
        return out

    def _world(self, t: float, p: np.ndarray, R: np.ndarray) -> Canvas:
        h, w = self.cam.height, self.cam.width
        rays = LazyRays(self.planes, R)
        cells = Rays.rotated(self.cell_bearings, R)
        canvas = Canvas(h, w, sky(cells, (w, h)))
        T_C_S = invert(np.block([[R, p[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
        full = (0, h, 0, w)
        quads = [(q, shade, big, outline, None) for q, shade, big, outline in self.world_quads]
        if self.storage_leaf:
            quads.append((self._leaf(t), 0.8, False, None, None))
        if self.scene.leaves is not None:  # leaves swaying in the wind (wind.py)
            quads += [(q, shade, False, None, disp) for q, shade, disp in self.scene.leaves.panels(t)]
        for q, shade, big, outline, disp in quads:
            outline = self._outline(q) if outline is None and not big else outline
            win = full if big else self._window((outline @ T_C_S[:3, :3].T) + T_C_S[:3, 3])
            if win is None:
                continue
            y0, y1, x0, x1 = win
            # Big non-marker planes are solved on the coarse grid (even-aligned window).
            if not q.name.startswith(("aruco", "tag")) and (y1 - y0) * (x1 - x0) > h * w / 10:
                win = (y0 - y0 % 2, y1 + y1 % 2, x0 - x0 % 2, x1 + x1 % 2)
                win = (win[0], min(win[1], h - h % 2), win[2], min(win[3], w - w % 2))
                coarse = cells.window(win[0] // 2, win[1] // 2, win[2] // 2, win[3] // 2)
                cast_quad(canvas, None, win, p, q, shade, coarse, displace=disp)
            else:
                cast_quad(canvas, rays.window(*win), win, p, q, shade, displace=disp)
        for sp, state in self.apple_states(t):
            if state == "gripper":
                continue
            pts = sp.center + np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * sp.radius
            win = self._window(pts @ T_C_S[:3, :3].T + T_C_S[:3, 3])
            if win is not None:
                cast_sphere(canvas, rays.window(*win), win, p, sp)
        return canvas

    def _blur(self, canvas: Canvas, t: float, exposure: float, p: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Average the world over the exposure: for sub-times tau, where does the
        scene point that a pixel sees at tau appear in the reference render?"""
        _, w_now = self.motion.camera_pose(np.array([t - exposure / 2, t + exposure / 2]))
        dR = R.T @ w_now[1] @ np.linalg.inv(R.T @ w_now[0])
        ang = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
        pix = ang * self.cam.fx
        n = int(min(8, np.ceil(pix / 1.0)))
        if n < 2:
            return canvas.color
        taus = t + exposure * (np.arange(n) / (n - 1) - 0.5)
        ps, Rs = self.motion.camera_pose(taus)
        depth = np.minimum(canvas.depth[::2, ::2], 50.0)[..., None]
        acc = np.zeros(canvas.color.shape, np.float32)
        h, w = self.cam.height, self.cam.width
        for pj, Rj in zip(ps, Rs):
            # point seen at tau: p_j + s R_j d ; in the reference camera: R^T (X - p)
            X = (self.half * depth) @ (R.T @ Rj).T.astype(np.float32) + (R.T @ (pj - p)).astype(np.float32)
            uv, _ = self.cam.project(X.reshape(-1, 3))
            uv = uv.reshape(X.shape[0], X.shape[1], 2).astype(np.float32)
            mx = cv2.resize(uv[..., 0], (w, h), interpolation=cv2.INTER_LINEAR)
            my = cv2.resize(uv[..., 1], (w, h), interpolation=cv2.INTER_LINEAR)
            acc += cv2.remap(canvas.color, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return cv2.convertScaleAbs(acc, alpha=1.0 / n)

    def _hidden_fingers(self, index: int) -> set[int]:
        """Finger markers made unreadable in this frame (mud, glare)."""
        if self.finger_dropout <= 0:
            return set()
        rng = np.random.default_rng([self.seed, 31, index])
        if rng.random() >= self.finger_dropout:
            return set()
        return [{sc.FINGER_IDS[0]}, {sc.FINGER_IDS[1]}, set(sc.FINGER_IDS)][int(rng.integers(0, 3))]

    def _leaf(self, t: float) -> sc.Quad:
        """A leaf swaying 4 cm in front of the storage marker: beside it most of the
        time, over one side of it about a third of the time (gaps of ~0.35 s)."""
        T = self.scene.T_S_storage.copy()
        phase = np.sin(2 * np.pi * t / 1.1 + 0.4)
        T[:3, 3] += T[:3, 2] * 0.04 + T[:3, 0] * (0.16 + 0.07 * phase) + T[:3, 1] * 0.03
        return sc.quad_from_pose(T, 0.08, 0.05, sc.flat_texture((45, 95, 35)), "leaf", one_sided=False)

    def _gripper(self, img: np.ndarray, t: float, width: float, hidden: set[int] = frozenset()) -> np.ndarray:
        """Paint the gripper (fixed to the camera) over the world, in place (uint8)."""
        h, w = self.cam.height, self.cam.width
        cv2.copyTo(self.housing_img, self.housing_mask, img)
        canvas = Canvas(h, w, img)
        zero = np.zeros(3)
        left, right = sc.finger_marker_poses(width)
        prims = []
        for T, mid in ((left, sc.FINGER_IDS[0]), (right, sc.FINGER_IDS[1])):
            plate = T.copy()
            plate[:3, 3] -= T[:3, 2] * 0.0008
            prims.append(sc.quad_from_pose(plate, 0.028, 0.05, sc.flat_texture((150, 150, 155)), "finger"))
            if mid not in hidden:
                prims.append(sc.aruco_quad(T, mid, sc.FINGER_SIZE))
            else:  # a smear of mud over the marker
                prims.append(sc.quad_from_pose(T, sc.FINGER_SIZE * 1.3, sc.FINGER_SIZE * 1.3, sc.flat_texture((90, 70, 50)), "mud"))
            # the finger reaching forward to the tip, seen nearly edge-on
            sign = np.sign(T[0, 3])
            tip = np.eye(4)
            tip[:3, :3] = np.stack([np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), np.array([-sign, 0, 0])], axis=1)
            tip[:3, 3] = [sign * (width / 2 + 0.003), sc.FINGER_Y + 0.004, 0.14]
            prims.append(sc.quad_from_pose(tip, 0.11, 0.03, sc.flat_texture((120, 120, 128)), "tip", one_sided=False))
        for q in prims:
            win = self._window(self._outline(q))
            if win is not None:
                cast_quad(canvas, Rays(*self.planes).window(*win), win, zero, q, 0.9)
        for sp, state in self.apple_states(t):
            if state == "gripper":
                held = sc.Sphere(sc.TCP_OFFSET.copy(), sp.radius, sp.color)
                pts = held.center + np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * sp.radius
                win = self._window(pts)
                if win is not None:
                    cast_sphere(canvas, Rays(*self.planes).window(*win), win, zero, held)
        return canvas.color

    def exposure(self, t: float) -> float:
        return float(self.exposure0 / brightness(np.array([t]), self.phases)[0])

    def render(self, index: int) -> np.ndarray:
        """Frame ``index`` (RGB uint8); its timestamp, index / fps, is the middle of its exposure."""
        t = index / self.fps
        p, R = self.motion.camera_pose(np.array([t]))
        p, R = p[0], R[0]
        canvas = self._world(t, p, R)
        img = self._blur(canvas, t, self.exposure(t), p, R)
        img = self._gripper(img, t, float(self.motion.width(np.array([t]))[0]), self._hidden_fingers(index))
        img = cv2.multiply(img, self.vignette3, scale=float(brightness(np.array([t]), self.phases)[0]), dtype=cv2.CV_32F)
        if self.lighting is not None:
            self.lighting.apply(img, power=0.5)
        return add_sensor_noise(img, np.random.default_rng([self.seed, 7, index]))


_NOISE_BANKS: dict[tuple[int, int], np.ndarray] = {}
_NOISE_MARGIN = 48


def _unit_noise(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A (h, w) field of unit Gaussian noise: a random window of a fixed, larger
    field with a random sign. Drawing fresh normals every frame cost more than
    the rest of the noise model; 97^2 * 2 windows are plenty to look random."""
    bank = _NOISE_BANKS.get(shape)
    if bank is None:
        m = _NOISE_MARGIN
        bank = np.random.default_rng(12345).standard_normal((shape[0] + 2 * m, shape[1] + 2 * m), dtype=np.float32)
        _NOISE_BANKS[shape] = bank
    y, x = rng.integers(0, 2 * _NOISE_MARGIN + 1, 2)
    win = bank[y : y + shape[0], x : x + shape[1]]
    return -win if rng.random() < 0.5 else win


def add_sensor_noise(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Read noise plus shot noise (variance grows with the signal) on a float RGB
    image; returns uint8."""
    lum = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    sigma = cv2.sqrt(cv2.add(cv2.multiply(lum, 0.08), 2.0))
    noise = cv2.multiply(_unit_noise(lum.shape, rng), sigma)
    img += noise[..., None]
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)
