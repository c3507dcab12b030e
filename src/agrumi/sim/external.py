"""Rendering of the static external cameras (pinhole with radial distortion).

The static scene is ray cast once per camera into an undistorted canvas. Each
frame then paints the moving things on top, farthest first: the gripper with its
body markers (textured quads by homography), the operator's hand and arm and
the apples. Motion blur averages several such paintings over the exposure;
hanging foliage sways in front of the lens; the final remap applies the lens
distortion, then brightness drift and sensor noise.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import invert
from . import scene as sc
from .motion import Motion
from .onboard import add_sensor_noise, brightness
from .raycast import Canvas, Rays, cast_quad, displaced, quad_shade, shaded_rgba, sky


class ExternalRenderer:
    def __init__(self, rig: sc.ExternalRig, scene: sc.Scene, motion: Motion, clock_offset: float, seed: int,
                 blackouts: list[tuple[float, float]] | None = None, fps: float = 30.0, lighting=None, gain: float = 1.0):
        self.rig, self.scene, self.motion, self.seed, self.fps = rig, scene, motion, seed, fps
        self.lighting, self.gain = lighting, gain  # session.Lighting (None: nominal) and this camera's own gain
        self.clock_offset = clock_offset
        self.blackouts = blackouts or []
        cam = rig.camera
        self.cam = cam
        # Where each distorted output pixel comes from in an undistorted canvas,
        # padded so that barrel distortion's corners stay inside it.
        yy, xx = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
        b = cam.unproject(np.stack([xx.ravel(), yy.ravel()], 1))
        xy = b[:, :2] / b[:, 2:3]
        u = cam.fx * xy[:, 0] + cam.cx
        v = cam.fy * xy[:, 1] + cam.cy
        self.pad = int(np.ceil(max(-u.min(), -v.min(), u.max() - cam.width, v.max() - cam.height, 0))) + 4
        self.map_x = (u + self.pad).reshape(cam.height, cam.width).astype(np.float32)
        self.map_y = (v + self.pad).reshape(cam.height, cam.width).astype(np.float32)
        self.K = np.array([[cam.fx, 0, cam.cx + self.pad], [0, cam.fy, cam.cy + self.pad], [0, 0, 1.0]])
        self.W, self.H = cam.width + 2 * self.pad, cam.height + 2 * self.pad
        self.T_C_S = invert(rig.T_S_cam)
        self.background = self._background()
        rng = np.random.default_rng([seed, 200 + rig.tag_id])
        self.foliage, self.foliage_alpha = self._hanging_foliage(rng)
        self.sway = rng.uniform(0, 2 * np.pi, 2)
        self.phases = rng.uniform(0, 2 * np.pi, 2)
        self.body = sc.body_markers()
        self.body_quads = [sc.aruco_quad(m.T_C_marker, m.id, m.size, cell_px=10) for m in self.body]
        self.flat_parts = self._gripper_parts()

    # -- static parts ---------------------------------------------------------------------
    def _background(self) -> np.ndarray:
        yy, xx = np.mgrid[0 : self.H, 0 : self.W].astype(np.float32)
        d = np.stack([(xx - self.K[0, 2]) / self.K[0, 0], (yy - self.K[1, 2]) / self.K[1, 1], np.ones_like(xx)], -1)
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        R, p = self.rig.T_S_cam[:3, :3], self.rig.T_S_cam[:3, 3]
        rays = Rays.rotated(d, R)
        canvas = Canvas(self.H, self.W, sky(rays))
        win = (0, self.H, 0, self.W)
        others = [q for q in self.scene.tag_quads if not q.name.endswith(str(self.rig.tag_id))]
        for q in self.scene.quads + others:
            cast_quad(canvas, rays, win, p, q, quad_shade(q))
        if self.scene.leaves is not None:
            # how far the static scene is along each ray: what hides a swaying leaf
            self.background_depth = canvas.depth
        return canvas.color

    def _hanging_foliage(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Leaves hanging in front of the lens: an RGBA layer in output pixels,
        denser at the top (the low cameras, at the foot of the trees, get the most)."""
        W, H = self.cam.width, self.cam.height
        img = np.zeros((H, W, 3), np.uint8)
        mask = np.zeros((H, W), np.uint8)
        low = self.rig.T_S_cam[2, 3] < 1.0
        n = int(rng.integers(12, 24)) if low else int(rng.integers(6, 12))
        # A user trims what hides the other cameras' tags and the middle of the
        # workspace: keep clusters off them.
        tags = [q.corners().mean(0) for q in self.scene.tag_quads if q.name.startswith("tag") and q.name != f"tag{self.rig.tag_id}"]
        keep_off = [self.cam.project((pt @ self.T_C_S[:3, :3].T + self.T_C_S[:3, 3])[None])[0][0] for pt in [*tags, self.scene.workspace_center]]
        placed = 0
        while placed < n:
            c = (int(rng.uniform(0, W)), int(H * rng.uniform(0, 1) ** 2.2))
            if any(np.hypot(c[0] - k[0], c[1] - k[1]) < 0.12 * W for k in keep_off):
                continue
            placed += 1
            for _ in range(int(rng.integers(4, 10))):
                cc = (c[0] + int(rng.normal(0, 30)), c[1] + int(rng.normal(0, 25)))
                ax = (int(rng.uniform(18, 45)), int(rng.uniform(7, 16)))
                ang = float(rng.uniform(0, 180))
                col = tuple(int(x) for x in (rng.uniform(25, 60), rng.uniform(60, 120), rng.uniform(15, 40)))
                cv2.ellipse(img, cc, ax, ang, 0, 360, col, -1, cv2.LINE_AA)
                cv2.ellipse(mask, cc, ax, ang, 0, 360, 255, -1, cv2.LINE_AA)
        # out of focus: they are a few tens of centimetres from the lens
        img = cv2.GaussianBlur(img, (0, 0), 2.5)
        alpha = cv2.GaussianBlur(mask, (0, 0), 2.5)
        return img, alpha

    def _gripper_parts(self) -> list[tuple[np.ndarray, tuple[int, int, int]]]:
        """Flat-shaded boxes of the gripper in the camera frame C, as 4-point faces."""
        def box(center, half, color):
            c, h = np.asarray(center, float), np.asarray(half, float)
            faces = []
            for axis in range(3):
                for sign in (-1, 1):
                    n = np.zeros(3)
                    n[axis] = sign
                    a1, a2 = [i for i in range(3) if i != axis]
                    e1, e2 = np.zeros(3), np.zeros(3)
                    e1[a1], e2[a2] = h[a1], h[a2]
                    fc = c + n * h[axis]
                    faces.append((np.stack([fc - e1 - e2, fc + e1 - e2, fc + e1 + e2, fc - e1 + e2]), n, color))
            return faces

        parts = []
        parts += box([0, 0, -0.005], [0.035, 0.026, 0.022], (20, 20, 22))  # the GoPro
        parts += box([0, -0.09, -0.06], [0.039, 0.039, 0.039], (170, 170, 175))  # marker cube
        parts += box([0, 0.035, 0.02], [0.06, 0.012, 0.05], (45, 45, 50))  # housing
        parts += box([0, 0.09, -0.06], [0.015, 0.05, 0.015], (40, 40, 45))  # handle
        for sign in (-1, 1):  # the lateral L brackets
            parts += box([sign * 0.12, 0.0, -0.07], [0.002, 0.03, 0.03], (160, 160, 165))
            parts += box([sign * 0.09, 0.035, -0.07], [0.03, 0.002, 0.03], (160, 160, 165))
            parts += box([sign * 0.07, 0.02, -0.07], [0.012, 0.01, 0.01], (60, 60, 65))  # arm to the body
        return parts

    # -- moving parts ---------------------------------------------------------------------
    def _project(self, pts_S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pc = pts_S @ self.T_C_S[:3, :3].T + self.T_C_S[:3, 3]
        z = pc[:, 2]
        ok = z > 0.05
        uv = (pc[:, :2] / np.where(ok, z, 1.0)[:, None]) * [self.K[0, 0], self.K[1, 1]] + self.K[:2, 2]
        return uv, ok

    def _paint(self, img: np.ndarray, t: float, leaves: list = ()) -> None:
        p, R = self.motion.camera_pose(np.array([t]))
        T_S_C = np.eye(4)
        T_S_C[:3, :3], T_S_C[:3, 3] = R[0], p[0]
        eye = self.rig.T_S_cam[:3, 3]
        items = []  # (distance, kind, payload)
        for q in self.body_quads:
            qs = q.transformed(T_S_C)
            c = qs.corners().mean(0)
            if np.dot(qs.normal, eye - c) > 0:
                items.append((np.linalg.norm(c - eye) - 0.002, "tex", qs))
        for pts, n, color in self.flat_parts:
            ps = pts @ T_S_C[:3, :3].T + T_S_C[:3, 3]
            ns = T_S_C[:3, :3] @ n
            c = ps.mean(0)
            if np.dot(ns, eye - c) > 0:
                shade = 0.6 + 0.4 * max(0.0, float(np.dot(ns, [0.35, -0.45, 0.82])))
                items.append((np.linalg.norm(c - eye), "flat", (ps, tuple(x * shade for x in color))))
        # the operator's hand round the handle and the forearm behind it
        hand = T_S_C[:3, :3] @ np.array([0.0, 0.12, -0.07]) + T_S_C[:3, 3]
        elbow = T_S_C[:3, :3] @ np.array([0.04, 0.30, -0.33]) + T_S_C[:3, 3]
        items.append((np.linalg.norm(elbow - eye), "limb", (elbow, hand, 0.035, (150, 110, 90))))
        items.append((np.linalg.norm(hand - eye), "ball", (hand, 0.048, (205, 150, 125))))
        items += [(dist, "leaf", patch) for dist, patch in leaves]
        for task in self.motion.tasks:
            a = self.scene.apples[task.apple]
            if t < task.contact_time:
                items.append((np.linalg.norm(a.center - eye), "ball", (a.center, a.radius, tuple(a.color))))
            elif t < task.open_time:
                c = T_S_C[:3, :3] @ sc.TCP_OFFSET + T_S_C[:3, 3]
                items.append((np.linalg.norm(c - eye), "ball", (c, a.radius, tuple(a.color))))
        for _, kind, payload in sorted(items, key=lambda x: -x[0]):
            if kind == "tex":
                self._paint_quad(img, payload)
            elif kind == "leaf":
                y0, y1, x0, x1, rgb, mask = payload
                cv2.copyTo(rgb, mask, img[y0:y1, x0:x1])
            elif kind == "flat":
                uv, ok = self._project(payload[0])
                if ok.all():
                    cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), payload[1], cv2.LINE_AA, shift=4)
            elif kind == "ball":
                c, r, color = payload
                uv, ok = self._project(np.array([c]))
                if ok[0]:
                    d = np.linalg.norm(c - eye)
                    cv2.circle(img, tuple(np.round(uv[0] * 16).astype(int)), int(16 * self.K[0, 0] * r / d), color, -1, cv2.LINE_AA, shift=4)
            else:
                a, b, r, color = payload
                uv, ok = self._project(np.array([a, b]))
                if ok.all():
                    d = np.linalg.norm((a + b) / 2 - eye)
                    th = max(1, int(2 * self.K[0, 0] * r / d))
                    cv2.line(img, tuple(np.round(uv[0]).astype(int)), tuple(np.round(uv[1]).astype(int)), color, th, cv2.LINE_AA)

    def _paint_quad(self, img: np.ndarray, q: sc.Quad) -> None:
        uv, ok = self._project(q.corners())
        if not ok.all():
            return
        x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 2, [self.W, self.H])
        if x0 >= x1 or y0 >= y1:
            return
        th, tw = q.texture.shape[:2]
        # Pixel centres are at integer coordinates (OpenCV's convention) in the
        # texture and the image alike: the texture's outer edge, at -0.5, lands
        # exactly on the projected corner.
        src = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], np.float32) - 0.5
        Hm = cv2.getPerspectiveTransform(src, (uv - [x0, y0]).astype(np.float32))
        roi = img[y0:y1, x0:x1]
        shade = 0.55 + 0.45 * max(0.0, float(np.dot(q.normal, [0.35, -0.45, 0.82])))
        tex = cv2.multiply(q.texture, (shade, shade, shade, 0))
        cv2.warpPerspective(tex, Hm, (x1 - x0, y1 - y0), dst=roi, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)

    def _leaf_patches(self, t: float) -> list[tuple[float, tuple]]:
        """The leaves swaying in the wind (wind.py) at session time ``t``, as
        image patches with their masks and distances, painted with the moving
        parts (the same for every sub-exposure: they hardly move in one)."""
        eye = self.rig.T_S_cam[:3, 3]
        out = []
        for q, shade, disp in self.scene.leaves.panels(t):
            patch = self._leaf_patch(q, shade, disp)
            if patch is not None:
                out.append((float(np.linalg.norm(q.corners().mean(0) - eye)), patch))
        return out

    def _leaf_patch(self, q: sc.Quad, shade: float, disp: np.ndarray) -> tuple | None:
        """A panel of leaves (an RGBA texture, its lookups displaced by the
        flutter) where it is nearer than the static scene: the wall just behind
        it shows through, the crate, the stand and the tags hide it."""
        uv, ok = self._project(q.corners())
        if not ok.all():
            return None
        x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int) - 1, 0)
        x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 2, [self.W, self.H])
        if x0 >= x1 or y0 >= y1:
            return None
        tex = shaded_rgba(q, shade)
        th, tw = tex.shape[:2]
        if getattr(self, "_unit_rays", None) is None:  # made where it renders, not pickled to it
            yy, xx = np.mgrid[0 : self.H, 0 : self.W].astype(np.float32)
            d = np.stack([(xx - self.K[0, 2]) / self.K[0, 0], (yy - self.K[1, 2]) / self.K[1, 1], np.ones_like(xx)], -1)
            self._unit_rays = tuple(np.ascontiguousarray(c, np.float32) for c in np.moveaxis(d / np.linalg.norm(d, axis=2, keepdims=True), 2, 0))
        # each pixel's ray meets the panel's plane: how far, and where in its texture
        R, o = self.T_C_S[:3, :3], self.T_C_S[:3, :3] @ q.origin + self.T_C_S[:3, 3]
        n_C, u_C, v_C = (R @ x for x in (q.normal, q.u, q.v))
        dx, dy, dz = (c[y0:y1, x0:x1] for c in self._unit_rays)
        dot = lambda v: dx * np.float32(v[0]) + dy * np.float32(v[1]) + dz * np.float32(v[2])  # noqa: E731
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.float32(o @ n_C) / dot(n_C)
        s[~np.isfinite(s)] = -1.0
        mx = (s * dot(u_C) - np.float32(o @ u_C)) * np.float32(tw / q.su) - np.float32(0.5)
        my = (s * dot(v_C) - np.float32(o @ v_C)) * np.float32(th / q.sv) - np.float32(0.5)
        mx, my = displaced(disp, mx, my, tw, th)
        rgba = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        m = ((rgba[..., 3] >= 128) & (s > 0) & (self.background_depth[y0:y1, x0:x1] > s)).view(np.uint8)
        if not m.any():
            return None
        return (y0, y1, x0, x1, cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), m)

    def _speed_px(self, t: float, exposure: float) -> float:
        pts = np.array([m.T_C_marker[:3, 3] for m in self.body])
        out = []
        for tt in (t - exposure / 2, t + exposure / 2):
            p, R = self.motion.camera_pose(np.array([tt]))
            out.append(self._project(pts @ R[0].T + p[0])[0])
        return float(np.max(np.linalg.norm(out[1] - out[0], axis=1)))

    def session_time(self, index: int) -> float:
        """Session time of frame ``index``: camera time index / fps plus the clock offset."""
        return index / self.fps + self.clock_offset

    def render(self, index: int) -> np.ndarray:
        t = self.session_time(index)
        E = self.rig.exposure_s
        n = int(np.clip(np.ceil(self._speed_px(t, E) / 1.5), 1, 8))
        taus = [t] if n == 1 else list(t + E * (np.arange(n) / (n - 1) - 0.5))
        leaves = self._leaf_patches(t) if self.scene.leaves is not None else []
        img = self.background.copy()
        self._paint(img, taus[0], leaves)
        if n > 1:
            acc = img.astype(np.float32)
            for tau in taus[1:]:
                sub = self.background.copy()
                self._paint(sub, tau, leaves)
                acc += sub
            img = cv2.convertScaleAbs(acc, alpha=1.0 / n)
        img = cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # leaves in front of the lens sway in the wind by a few pixels
        dx, dy = 3.0 * np.sin(2 * np.pi * 0.4 * t + self.sway[0]), 2.0 * np.sin(2 * np.pi * 0.27 * t + self.sway[1])
        M = np.float32([[1, 0, dx], [0, 1, dy]])
        size = (self.cam.width, self.cam.height)
        fol = cv2.warpAffine(self.foliage, M, size).astype(np.float32)
        alpha = cv2.warpAffine(self.foliage_alpha, M, size).astype(np.float32) * np.float32(1 / 255)
        img = cv2.blendLinear(img.astype(np.float32), fol, 1.0 - alpha, alpha)
        if any(a <= t < b for a, b in self.blackouts):
            # a hand or a leaf right in front of the lens: far out of focus, so
            # nothing of the scene survives, only a dim smooth shading (a dimmed
            # scene would still show the markers to the detector)
            img = cv2.GaussianBlur(img, (0, 0), 40) * np.float32(0.15) + np.float32(20.0)
        img *= np.float32(brightness(np.array([t]), self.phases)[0])
        if self.lighting is not None:
            # fixed exposure: the session's light passes through whole
            self.lighting.apply(img, self.gain)
        return add_sensor_noise(img, np.random.default_rng([self.seed, 11 + self.rig.tag_id, index]))


def render_board_video(path, cam, spec, poses, fps: float = 30.0, seed: int = 0) -> None:
    """A video of a flat board image (the board's own ``generateImage``) seen by
    ``cam`` (a PinholeCamera, distortion included) at each pose T_cam_board
    (4x4): every output pixel's ray, undistorted, meets the board's plane."""
    from ..video import VideoWriter

    board = spec.board()
    cols, rows = spec.squares
    px_per_m = 4000.0
    tex = board.generateImage((int(cols * spec.square_m * px_per_m), int(rows * spec.square_m * px_per_m)), marginSize=0)
    yy, xx = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    pts = np.stack([xx.ravel(), yy.ravel()], 1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(pts, cam.K, cam.D).reshape(-1, 2)
    rays = np.concatenate([rays, np.ones((len(rays), 1))], 1)
    rng = np.random.default_rng(seed)
    with VideoWriter(path, cam.width, cam.height, fps) as w:
        for T in poses:
            R, t = T[:3, :3], T[:3, 3]
            n = R[:, 2]  # the board's plane: z = 0 in its frame
            s = (n @ t) / (rays @ n)
            X = (rays * s[:, None] - t) @ R  # board-frame points
            u = (X[:, 0] * px_per_m).astype(np.float32).reshape(cam.height, cam.width)
            v = (X[:, 1] * px_per_m).astype(np.float32).reshape(cam.height, cam.width)
            img = cv2.remap(tex, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=128)
            img = np.clip(img.astype(np.float32) * 0.8 + 25 + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
            w.write(cv2.cvtColor(img, cv2.COLOR_GRAY2RGB))
