"""Ray casting of textured quads and shaded spheres on per-pixel bearing arrays.

Used for the fisheye on-board camera (every frame: nothing about a fisheye is a
homography) and for the static background of the external cameras. Everything
is float32 on (H, W) component arrays, since that is what numpy does fast.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scene import Quad, Sphere

SUN = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
FAR = 1e4


@dataclass
class Rays:
    """Ray directions of a pixel grid (or a window of it) as three (h, w) arrays."""

    dx: np.ndarray
    dy: np.ndarray
    dz: np.ndarray

    @classmethod
    def rotated(cls, bearings: np.ndarray, R: np.ndarray) -> "Rays":
        """Bearings (H, W, 3) in the camera frame, turned into the parent frame by R."""
        d = bearings.astype(np.float32, copy=False) @ R.T.astype(np.float32)
        return cls(d[..., 0], d[..., 1], d[..., 2])

    def window(self, y0: int, y1: int, x0: int, x1: int) -> "Rays":
        return Rays(self.dx[y0:y1, x0:x1], self.dy[y0:y1, x0:x1], self.dz[y0:y1, x0:x1])


    def dot(self, v: np.ndarray) -> np.ndarray:
        return self.dx * np.float32(v[0]) + self.dy * np.float32(v[1]) + self.dz * np.float32(v[2])


class LazyRays:
    """Camera-frame bearings (H, W, 3) and a rotation, turned into parent-frame
    rays only for the windows asked for: most quads cover a small part of the image."""

    def __init__(self, planes: tuple[np.ndarray, np.ndarray, np.ndarray], R: np.ndarray):
        """``planes``: the bearings' x, y, z components as contiguous (H, W) arrays."""
        self.planes, self.R = planes, R.astype(np.float32)

    def window(self, y0: int, y1: int, x0: int, x1: int) -> Rays:
        bx, by, bz = (p[y0:y1, x0:x1] for p in self.planes)
        R = self.R
        return Rays(*(bx * R[i, 0] + by * R[i, 1] + bz * R[i, 2] for i in range(3)))


class Canvas:
    """Colour (H, W, 3) uint8 and depth (H, W) float32 buffers with z-tested writes."""

    def __init__(self, h: int, w: int, background: np.ndarray | None = None):
        """``background`` (uint8, used in place) or black."""
        if background is None:
            self.color = np.zeros((h, w, 3), np.uint8)
        else:
            if background.dtype != np.uint8:
                raise TypeError("Canvas background must be uint8")
            self.color = background
        self.depth = np.full((h, w), FAR, np.float32)

    def write(self, win: tuple[int, int, int, int], hit: np.ndarray, s: np.ndarray, color: np.ndarray) -> None:
        y0, y1, x0, x1 = win
        d = self.depth[y0:y1, x0:x1]
        m = (hit & (s < d)).view(np.uint8)
        # cv2.copyTo writes through numpy views in place, ~10x faster than np.copyto(where=)
        cv2.copyTo(s, m, d)
        cv2.copyTo(color, m, self.color[y0:y1, x0:x1])


def sky(rays: Rays, size: tuple[int, int] | None = None) -> np.ndarray:
    """A sky gradient (uint8, ``size`` = (w, h), default the rays' grid) for rays
    that hit nothing (z is up). It is smooth, so it is computed on a coarse grid
    (every other ray) and upsampled."""
    horizon = np.array([215, 225, 235], np.float32)
    zenith = np.array([110, 160, 225], np.float32)
    w, h = size or rays.dz.shape[::-1]
    t = np.sqrt(np.clip(rays.dz[::2, ::2], 0, 1))[..., None]
    small = (horizon + t * (zenith - horizon)).astype(np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _intersect(rays: Rays, origin: np.ndarray, q: Quad) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray parameter s and quad coordinates (a, b) of each ray's hit with the
    quad's plane (s <= 0: no hit in front; back faces of one-sided quads: s = -1)."""
    n = q.normal
    denom = rays.dot(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.float32(np.dot(q.origin - origin, n)) / denom
    s[~np.isfinite(s)] = -1.0
    if q.one_sided:
        s[denom >= 0] = -1.0
    ou, ov = np.dot(origin - q.origin, q.u), np.dot(origin - q.origin, q.v)
    a = np.float32(ou) + s * rays.dot(q.u)
    b = np.float32(ov) + s * rays.dot(q.v)
    return s, a, b


def cast_quad(
    canvas: Canvas,
    rays: Rays | None,
    win: tuple[int, int, int, int],
    origin: np.ndarray,
    q: Quad,
    shade: float,
    coarse: Rays | None = None,
    displace: np.ndarray | None = None,
) -> None:
    """Intersect the window's rays (from ``origin``) with a quad and write its texture.

    With ``coarse`` (the same window's rays at the centres of 2x2 pixel cells), the
    plane geometry is solved on that grid and interpolated: it is smooth across a
    plane, and this quarters the work for the big wall and ground planes
    (``rays`` is then not needed). ``displace``: (n, n, 2) shifts of the
    texture lookups (texture px) on an n x n grid over the texture, added
    interpolated (leaves fluttering in the wind, wind.py).
    """
    if coarse is not None:
        sc_, ac, bc = _intersect(coarse, origin, q)
        size = (win[3] - win[2], win[1] - win[0])
        s, a, b = (cv2.resize(x, size, interpolation=cv2.INTER_LINEAR) for x in (sc_, ac, bc))
    else:
        s, a, b = _intersect(rays, origin, q)
    tex = shaded_rgba(q, shade)
    th, tw = tex.shape[:2]
    mx = a * np.float32(tw / q.su) - np.float32(0.5)
    my = b * np.float32(th / q.sv) - np.float32(0.5)
    if displace is not None:
        mx, my = displaced(displace, mx, my, tw, th)
    # The alpha channel (0 outside the texture) tells inside from outside the
    # quad, so no separate bounds test is needed.
    rgba = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    hit = (rgba[..., 3] >= 128) & (s > 1e-4)
    canvas.write(win, hit, s, cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB))


def displaced(displace: np.ndarray, mx: np.ndarray, my: np.ndarray, tw: int, th: int) -> tuple[np.ndarray, np.ndarray]:
    """Texture lookups ``mx``, ``my`` (px of a ``tw`` x ``th`` texture) moved
    by ``displace`` ((n, n, 2) shifts in px on an n x n grid over the texture)."""
    n = displace.shape[0]
    d = cv2.remap(displace, mx * np.float32((n - 1) / (tw - 1)), my * np.float32((n - 1) / (th - 1)), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE)
    return mx + d[..., 0], my + d[..., 1]


_SHADED: dict[tuple[int, float], tuple[np.ndarray, np.ndarray]] = {}


def shaded_rgba(q: Quad, shade: float) -> np.ndarray:
    """The quad's texture times its shading, with an opaque alpha channel (an
    RGBA texture keeps its own: 0 is a hole, e.g. round a leaf). Cached by the
    texture's identity; the cache holds the texture too, so an id is never
    reused while its entry lives (textures are made once, see scene.py)."""
    key = (id(q.texture), round(shade, 6))
    hit = _SHADED.get(key)
    if hit is None:
        alpha = q.texture[..., 3] if q.texture.shape[2] == 4 else np.full(q.texture.shape[:2], 255, np.uint8)
        rgb = np.clip(q.texture[..., :3].astype(np.float32) * shade, 0, 255).astype(np.uint8)
        hit = (q.texture, np.dstack([rgb, alpha]))
        _SHADED[key] = hit
    return hit[1]


def cast_sphere(canvas: Canvas, rays: Rays, win: tuple[int, int, int, int], origin: np.ndarray, sp: Sphere) -> None:
    oc = origin - sp.center
    b = rays.dot(oc)
    c = np.float32(oc @ oc - sp.radius**2)
    disc = b * b - c
    hit = disc > 0
    if not hit.any():
        return
    s = -b - np.sqrt(np.maximum(disc, 0))
    hit &= s > 1e-4
    nx = (np.float32(oc[0]) + s * rays.dx) / np.float32(sp.radius)
    ny = (np.float32(oc[1]) + s * rays.dy) / np.float32(sp.radius)
    nz = (np.float32(oc[2]) + s * rays.dz) / np.float32(sp.radius)
    lam = np.clip(nx * SUN[0] + ny * SUN[1] + nz * SUN[2], 0, 1)
    streak = 1.0 + 0.08 * np.sin(23.0 * nx) * np.sin(19.0 * nz)
    shade = (0.35 + 0.65 * lam) * streak
    color = sp.color.astype(np.float32)[None, None] * shade[..., None] + (lam**24 * 120)[..., None]
    canvas.write(win, hit, s, np.clip(color, 0, 255).astype(np.uint8))


def quad_shade(q: Quad) -> float:
    """Lambert shading of a flat quad under the sun, with sky fill; two-sided
    quads are lit on whichever side faces the sun."""
    c = float(np.dot(q.normal, SUN))
    return 0.55 + 0.45 * (abs(c) if not q.one_sided else max(c, 0.0))
