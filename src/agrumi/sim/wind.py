"""Leaves that sway in the wind in front of the orchard wall (``--wind``).

A real orchard is not a static scene: its outer leaves move in every breeze,
and a SLAM system that takes them for landmarks is misled. ``wind_leaves``
hangs a layer of leaves 5-18 cm in front of the foliage wall, over the part of
it the on-board camera sees behind the apples and the crate: overlapping
panels of about 0.7 m (one two-sided quad each, its RGBA texture holding some
130 leaves of 4-9 cm in clusters, about a third of its area). Everything moves
as a function of the session time alone, so every camera (on-board and
external) sees the same leaves at the same instant:

- sway: each panel (a branch) moves along its own direction, mostly along
  the row, the wind's way, by ``SWAY_M_PER_M_S`` x the wind speed: a sum of
  three sinusoids of 0.25-0.9 Hz with random phases;
- flutter: the leaves move against each other by up to
  ``FLUTTER_M_PER_M_S`` x the wind speed: the panel's texture is warped by a
  smooth displacement field (plane waves of 8-25 cm wavelength at 0.8-3 Hz),
  so leaves a hand apart move apart;
- gusts: both are scaled by a gust envelope (periods 6.7 and 2.3 s, factor
  0.25-1.75) that travels along the row at the wind speed.

The wind speed is in m/s at the canopy (a light air 1, a gentle breeze 3-5, a
fresh breeze 8-10; ``TYPICAL_WIND_M_S`` = 3 is what the benchmarks use); 0
means no such leaves at all (the still scene of before). All draws come from
the generator given (the session seeds it with ``[seed, 1900]``), none from
the session's own.

The leaves are scenery: they never touch the ground truth. As a picker's and
a user's hands would, a leaf is left out where, wherever the wind takes it,
it would touch the gripper along its path or an apple, or cross the line from
an external camera to the gripper's body along the path or to another
camera's tag, or from the on-board camera to the storage marker (which stands
in front of them anyway).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from . import scene as sc
from .raycast import quad_shade

#: sway of a panel (a branch) per m/s of wind (m): 1.8 cm at 3 m/s
SWAY_M_PER_M_S = 0.006
#: flutter of the leaves against each other per m/s of wind (m): 1.2 cm at 3 m/s
FLUTTER_M_PER_M_S = 0.004
#: the gust envelope's largest factor on both
GUST_MAX = 1.75
#: the largest wind speed accepted (m/s): nobody harvests in a gale
MAX_WIND_M_S = 15.0
#: the value the benchmarks use: a gentle breeze
TYPICAL_WIND_M_S = 3.0
#: where the panels' centres go: x and z in front of the wall (m), their
#: distance in front of it, their pitch and edge
REGION_X, REGION_Z, DEPTH = (-1.5, 1.3), (0.55, 2.3), (0.05, 0.18)
PITCH_M, PANEL_M = 0.45, 0.70
#: texture edge of a panel (px): ~370 px/m, near the wall's 512
PANEL_PX = 256
#: clearance (m) a leaf keeps from the gripper and an apple, and from a sight
#: line, beyond its own size and the most the wind moves it
CLEAR_M, SIGHT_CLEAR_M = 0.03, 0.01


def _gust(t: float, x: np.ndarray, phases: np.ndarray, speed: float) -> np.ndarray:
    """The gust envelope at time t for panels at ``x`` along the row."""
    tt = t - x / max(speed, 1.0)
    g = 1.0 + 0.5 * np.sin(2 * np.pi * tt / 6.7 + phases[0]) + 0.25 * np.sin(2 * np.pi * tt / 2.3 + phases[1])
    return np.maximum(g, 0.25)


def max_motion_m(wind_m_s: float) -> float:
    """The farthest any leaf gets from its place at rest."""
    return GUST_MAX * (SWAY_M_PER_M_S + FLUTTER_M_PER_M_S) * wind_m_s


def _leaf_polygon(c: np.ndarray, length: float, ang: float) -> np.ndarray:
    """A pointed leaf with its stalk at ``c``: (24, 2) outline points (px)."""
    d = np.array([np.cos(ang), np.sin(ang)])
    n = np.array([-d[1], d[0]])
    u = np.linspace(0, 1, 12)
    half = 0.2 * length * np.sin(np.pi * u**0.8) ** 0.9
    left = c + np.outer(u * length, d) + np.outer(half, n)
    right = c + np.outer(u * length, d) - np.outer(half, n)
    return np.vstack([left, right[::-1]])


def gripper_points(p_S_C: np.ndarray, R_S_C: np.ndarray) -> np.ndarray:
    """(N*k, 3) points of the gripper at N on-board camera poses: the camera, its
    body markers, the fingertips and the hand (what a leaf must not touch and
    what an external camera must see)."""
    local = [np.zeros(3), sc.TCP_OFFSET, np.array([0.05, 0.05, 0.12]), np.array([-0.05, 0.05, 0.12]),
             np.array([0.0, 0.12, -0.07])] + [m.T_C_marker[:3, 3] for m in sc.body_markers()]
    L = np.array(local)
    return (np.einsum("nij,kj->nki", R_S_C, L) + p_S_C[:, None]).reshape(-1, 3)


def _hidden_sight(x: np.ndarray, r: np.ndarray, eye: np.ndarray, targets: np.ndarray, chunk: int = 512) -> np.ndarray:
    """(N,) whether a ball (x, r) crosses a sight line from ``eye`` to any target."""
    out = np.zeros(len(x), bool)
    b = targets - eye
    bl = np.linalg.norm(b, axis=1)
    bu = b / bl[:, None]
    for k in range(0, len(x), chunk):
        v = x[k : k + chunk] - eye
        along = v @ bu.T  # (n, m) the ball's centre along each sight line
        perp2 = np.einsum("ni,ni->n", v, v)[:, None] - along**2
        rr = r[k : k + chunk, None]
        out[k : k + chunk] = ((along > 0) & (along < bl[None] + rr) & (perp2 < rr**2)).any(1)
    return out


def _sheet_points(q: sc.Quad) -> np.ndarray:
    """A 3x3 grid over a printed sheet (its corners, edge middles and centre)."""
    s = np.array([0.0, 0.5, 1.0])
    return np.array([q.origin + a * q.su * q.u + b * q.sv * q.v for a in s for b in s])


#: the flutter's coarse grid over a panel's texture (samples a side)
FLUTTER_GRID = 17
_GRID: tuple | None = None


def _grid() -> tuple[np.ndarray, np.ndarray]:
    """The texture coordinates (px) of the flutter's coarse grid."""
    global _GRID
    if _GRID is None:
        n = FLUTTER_GRID
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32) * np.float32((PANEL_PX - 1) / (n - 1))
        _GRID = (xx, yy)
    return _GRID


@dataclass
class WindLeaves:
    """Panels of leaves that sway in the wind (see the module docstring)."""

    wind_m_s: float
    centre: np.ndarray  # (N,3) rest centre of each panel
    R: np.ndarray  # (N,3,3) rest orientation: columns texture-right (u), texture-down (v), normal
    size: float  # panel edge (m)
    textures: list[np.ndarray]  # (N) RGBA, PANEL_PX square (alpha 0 between the leaves)
    shades: np.ndarray  # (N,) each panel's shading at rest
    n_leaves: int  # leaves kept over all panels
    sway_dir: np.ndarray  # (N,3)
    sway_f: np.ndarray  # (N,3) Hz
    sway_ph: np.ndarray  # (N,3)
    wave_k: np.ndarray  # (N,2,3,2) flutter: wave vectors (rad/px), per displacement axis and wave
    wave_f: np.ndarray  # (N,2,3) Hz
    wave_ph: np.ndarray  # (N,2,3)
    gust_ph: np.ndarray  # (2,)

    def __len__(self) -> int:
        return len(self.centre)

    def _gusts(self, t: float) -> np.ndarray:
        return _gust(t, self.centre[:, 0], self.gust_ph, self.wind_m_s)

    def quad(self, i: int, t: float, gust: float | None = None) -> sc.Quad:
        """Panel ``i`` at session time ``t`` (the texture it carries is the one at rest)."""
        g = self._gusts(t)[i] if gust is None else gust
        w = np.array([0.6, 0.3, 0.1])
        sway = float((np.sin(2 * np.pi * self.sway_f[i] * t + self.sway_ph[i]) * w).sum()) * g * SWAY_M_PER_M_S * self.wind_m_s
        u, v = self.R[i, :, 0], self.R[i, :, 1]
        c = self.centre[i] + sway * self.sway_dir[i]
        return sc.Quad(c - (u + v) * self.size / 2, u, v, self.size, self.size, self.textures[i], False, "leaves")

    def displacement(self, t: float, gust: np.ndarray | None = None) -> np.ndarray:
        """(N, FLUTTER_GRID, FLUTTER_GRID, 2) float32: the flutter at session
        time ``t``, on a coarse grid over each panel's texture: where (in
        texture px) each texture lookup moves. Renderers add it, interpolated,
        to the texture coordinates they sample (raycast.cast_quad's ``displace``)."""
        g = self._gusts(t) if gust is None else gust
        amp = (g * FLUTTER_M_PER_M_S * self.wind_m_s * PANEL_PX / self.size).astype(np.float32)  # px
        xx, yy = _grid()
        w = np.array([0.6, 0.3, 0.1], np.float32)
        # (N, 2 axes, 3 waves, n, n)
        phase = self.wave_k[..., 0, None, None] * xx + self.wave_k[..., 1, None, None] * yy \
            + (2 * np.pi * self.wave_f * t + self.wave_ph).astype(np.float32)[..., None, None]
        d = (np.sin(phase) * w[None, None, :, None, None]).sum(2)
        return np.ascontiguousarray(np.moveaxis(d * amp[:, None, None, None], 1, -1))

    def panels(self, t: float) -> list[tuple[sc.Quad, float, np.ndarray]]:
        """Every panel at session time ``t``: its quad (carrying its texture at
        rest), its shading and its flutter (``displacement``)."""
        g = self._gusts(t)
        disp = self.displacement(t, g)
        return [(self.quad(i, t, g[i]), float(self.shades[i]), disp[i]) for i in range(len(self))]


def wind_leaves(rng: np.random.Generator, scene: sc.Scene, wind_m_s: float, path: np.ndarray | None = None,
                onboard: np.ndarray | None = None) -> WindLeaves | None:
    """A layer of leaves in front of ``scene``'s wall for a wind of ``wind_m_s``
    m/s (None at 0). ``path``: points of the gripper over the session
    (gripper_points; default: the scene's nominal workspace) that no leaf may
    reach nor hide from an external camera; ``onboard``: the on-board camera's
    positions, from which no leaf may hide the storage marker."""
    if not wind_m_s > 0:
        return None
    if path is None:
        w = scene.workspace
        path = np.vstack([w, w + [0, 0, 0.20], w + [0, 0, -0.10]])
    moved = max_motion_m(wind_m_s)
    # the panels: a jittered grid, each a little tilted
    xs = np.arange(REGION_X[0], REGION_X[1] + 1e-9, PITCH_M)
    zs = np.arange(REGION_Z[0], REGION_Z[1] + 1e-9, PITCH_M)
    panels = []
    for z in zs:
        for x in xs:
            c = np.array([x + rng.uniform(-0.1, 0.1), sc.WALL_Y - rng.uniform(*DEPTH), z + rng.uniform(-0.1, 0.1)])
            normal = np.array([0.0, -1.0, 0.0]) + rng.normal(0, 0.15, 3) * [1, 0, 1]
            normal /= np.linalg.norm(normal)
            down = np.array([rng.normal(0, 0.15), 0.0, -1.0])
            v = down - normal * (down @ normal)
            v /= np.linalg.norm(v)
            u = np.cross(v, normal)  # texture right; v x u = normal faces the alley
            panels.append((c, np.stack([u, v, normal], 1)))
    # the leaves of every panel: clusters of 6-12 round 10-16 cluster centres,
    # fewer towards the panel's edge so that the panels blend into each other
    px_m = PANEL_PX / PANEL_M
    leaves = []  # (panel, stalk px (2,), length px, angle, colour)
    for k in range(len(panels)):
        for _ in range(int(rng.integers(10, 17))):
            rad, a = 0.38 * PANEL_PX * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
            cc = PANEL_PX / 2 + rad * np.array([np.cos(a), np.sin(a)])
            g = rng.uniform(0.75, 1.35)
            base = np.array([rng.uniform(40, 75), rng.uniform(100, 155), rng.uniform(25, 50)]) * g
            main = rng.uniform(0, 2 * np.pi)
            for _ in range(int(rng.integers(6, 13))):
                stalk = cc + rng.normal(0, 0.045 * px_m, 2)
                length = rng.uniform(0.04, 0.09) * px_m
                ang = main + rng.normal(0, 0.9)
                col = np.clip(base * rng.uniform(0.85, 1.15), 0, 255)
                leaves.append((k, stalk, length, ang, col))
    # where each leaf is at rest (its middle), and what it must keep clear of
    mid = np.array([s + 0.5 * L * np.array([np.cos(a), np.sin(a)]) for _, s, L, a, _ in leaves])
    P = np.array([panels[k][0] for k, *_ in leaves])
    U = np.array([panels[k][1][:, 0] for k, *_ in leaves])
    V = np.array([panels[k][1][:, 1] for k, *_ in leaves])
    X = P + (mid[:, :1] / px_m - PANEL_M / 2) * U + (mid[:, 1:] / px_m - PANEL_M / 2) * V
    r = np.array([0.5 * L / px_m for _, _, L, _, _ in leaves]) + moved
    bad = cKDTree(path).query(X)[0] < r + CLEAR_M  # the gripper would brush it
    for a in scene.apples:
        bad |= np.linalg.norm(X - a.center, axis=1) < r + a.radius + CLEAR_M
    tags = {q.name: _sheet_points(q) for q in scene.tag_quads if q.name.startswith("tag")}
    for rig in scene.rigs:
        eye = rig.T_S_cam[:3, 3]
        targets = np.vstack([path] + [pts for name, pts in tags.items() if name != f"tag{rig.tag_id}"])
        todo = ~bad
        bad[todo] |= _hidden_sight(X[todo], r[todo] + SIGHT_CLEAR_M, eye, targets)
    if onboard is not None:
        sheet = _sheet_points(next(q for q in scene.quads if q.name == f"aruco{sc.STORAGE_ID}"))
        for e in onboard[np.linalg.norm(onboard - scene.T_S_storage[:3, 3], axis=1) < 1.0][::3]:
            todo = ~bad
            bad[todo] |= _hidden_sight(X[todo], r[todo] + SIGHT_CLEAR_M, e, sheet)
    # draw the leaves kept, panel by panel
    textures, shades, keep_panels = [], [], []
    kept = 0
    for k, (c, R) in enumerate(panels):
        mine = [leaf for leaf, b in zip(leaves, bad) if leaf[0] == k and not b]
        if not mine:
            continue
        img = np.zeros((PANEL_PX, PANEL_PX, 4), np.uint8)
        for _, stalk, length, ang, col in mine:
            poly = _leaf_polygon(stalk, length, ang)
            cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], (*col.astype(int).tolist(), 255), cv2.LINE_AA, shift=4)
            # the lit half and the midrib: texture inside the leaf for a feature detector
            d = np.array([np.cos(ang), np.sin(ang)])
            half = np.vstack([poly[:12], (stalk + np.outer(np.linspace(0, 1, 12) * length, d))[::-1]])
            lit = np.clip(col * 1.2, 0, 255).astype(int).tolist()
            cv2.fillPoly(img, [np.round(half * 16).astype(np.int32)], (*lit, 255), cv2.LINE_AA, shift=4)
            rib = np.clip(col * 1.5, 0, 255).astype(int).tolist()
            cv2.line(img, tuple(np.round(stalk).astype(int)), tuple(np.round(stalk + length * d).astype(int)), (*rib, 255), 1, cv2.LINE_AA)
        img[..., 3] = np.where(img[..., 3] >= 128, 255, 0).astype(np.uint8)
        q = sc.Quad(c - (R[:, 0] + R[:, 1]) * PANEL_M / 2, R[:, 0], R[:, 1], PANEL_M, PANEL_M, img, False, "leaves")
        textures.append(img)
        shades.append(quad_shade(q))
        keep_panels.append(k)
        kept += len(mine)
    if not keep_panels:
        return None
    n = len(keep_panels)
    d = rng.normal(0, 0.3, (n, 3)) + [1.0, 0.0, 0.0]  # mostly along the row, the wind's way
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lam = rng.uniform(0.08, 0.25, (n, 2, 3)) * px_m  # flutter wavelengths (px)
    th = rng.uniform(0, 2 * np.pi, (n, 2, 3))
    k = (2 * np.pi / lam)[..., None] * np.stack([np.cos(th), np.sin(th)], -1)
    return WindLeaves(
        float(wind_m_s), np.array([panels[i][0] for i in keep_panels]), np.array([panels[i][1] for i in keep_panels]), PANEL_M,
        textures, np.array(shades), kept, d, rng.uniform(0.25, 0.9, (n, 3)), rng.uniform(0, 2 * np.pi, (n, 3)),
        k.astype(np.float32), rng.uniform(0.8, 3.0, (n, 2, 3)), rng.uniform(0, 2 * np.pi, (n, 2, 3)), rng.uniform(0, 2 * np.pi, 2))
