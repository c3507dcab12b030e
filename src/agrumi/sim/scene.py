"""The simulated orchard scene, the gripper and the external camera rig.

Everything is placed in a level *scene* frame S (z up, gravity along -z, the
orchard wall at y = WALL_Y facing -y, the operator on the -y side). The session's
world frame W is the frame of the AprilTag under cam0, which is not level;
``Scene.T_S_W`` relates the two and everything written to disk is in W.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from .. import markers
from ..camera import PinholeCamera
from ..geometry import invert, look_at, rotation_about, transform_from_rt

WALL_Y = 1.0
ARUCO_DICT = "DICT_4X4_50"
STORAGE_ID, STORAGE_SIZE = 12, 0.16  # UMI's 160 mm table-marker id range 12-19
TAG_SIZE = 0.20  # tag36h11 black-border edge: fits an A3 sheet with its white margin
#: the tag edges a user can print with their white margin on A3, A2 and A1: a
#: far layout gets a bigger tag (the smallest that its viewers see well enough)
TAG_PRINT_SIZES = (0.20, 0.30, 0.45)
#: a tag counts as seen by another camera when its black square spans this many
#: pixels (the square root of its area in the image): 5-px cells, what the quick
#: preset's cameras saw of a 20 cm tag 2 m away (pupil-apriltags still reads
#: 20-px tags face on, but their poses are poor)...
MIN_TAG_PX = 40.0
#: ...and faces it within this angle (a 20 cm tag 3 m away at 60 deg was never read)
MAX_TAG_ANGLE_DEG = 50.0
#: a camera far from the workspace has a longer lens, so that a 60 mm cube marker
#: at the workspace centre spans at least this many pixels, the 45 mm lateral
#: ones 15 (ArUco misses many blurred 4x4 markers below ~15 px); nearer
#: cameras keep the ~85 deg lens
MIN_CUBE_PX = 20.0
WIDE_F = 0.55  # focal length / image width of the widest lens, ~85 deg
FINGER_IDS, FINGER_SIZE = (0, 1), 0.016  # UMI's gripper-0 finger markers
FINGER_DEPTH = 0.072  # UMI get_gripper_width nominal_z
FINGER_Y = 0.047  # finger markers sit below the optical axis
FINGER_MARKER_OFFSET = 0.0135  # marker centre to the inner jaw face (x)
MAX_WIDTH = 0.086  # jaw gap fully open
TCP_OFFSET = np.array([0.0, 0.045, 0.17])  # between the fingertips, camera frame
LATERAL_SIZE = 0.045  # lateral-piece markers: with their white margin they fill a 6 cm plate


@dataclass
class Quad:
    """A planar rectangle ``origin + a*u + b*v`` (0<=a<=su, 0<=b<=sv) carrying a
    texture whose pixel (x, y) is at a = x/W*su, b = y/H*sv. Seen from its front,
    u runs right and v down (like image axes), so the front normal is ``v x u``;
    one-sided quads are invisible from behind."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    su: float
    sv: float
    texture: np.ndarray
    one_sided: bool = True
    name: str = ""

    @functools.cached_property
    def normal(self) -> np.ndarray:
        """Unit normal of the front face (towards a viewer who sees the texture
        upright). Computed once: a quad is never changed in place (transformed
        makes a new one), and the renderers ask for it on every frame."""
        return np.cross(self.v, self.u)

    def corners(self) -> np.ndarray:
        o, u, v = self.origin, self.u * self.su, self.v * self.sv
        return np.stack([o, o + u, o + u + v, o + v])

    def transformed(self, T: np.ndarray) -> "Quad":
        R, t = T[:3, :3], T[:3, 3]
        return Quad(R @ self.origin + t, R @ self.u, R @ self.v, self.su, self.sv, self.texture, self.one_sided, self.name)


@dataclass
class Sphere:
    center: np.ndarray
    radius: float
    color: np.ndarray  # RGB float 0..255


def quad_from_pose(T_parent_q: np.ndarray, width: float, height: float, texture: np.ndarray, name: str = "", one_sided=True) -> Quad:
    """A quad centred on a pose: u along its x axis, v along its -y axis, so the
    front face is the pose's +z (OpenCV's marker convention)."""
    R, t = T_parent_q[:3, :3], T_parent_q[:3, 3]
    u, v = R[:, 0], -R[:, 1]
    origin = t - u * width / 2 - v * height / 2
    return Quad(origin, u, v, width, height, texture, one_sided, name)


def _with_margin(img: np.ndarray, cells: int, cell_px: int, value: int = 255) -> np.ndarray:
    m = cells * cell_px
    return cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=value)


# Textures are made once and shared (the renderers cache shaded copies by identity).
@functools.lru_cache(maxsize=None)
def aruco_texture(marker_id: int, margin_cells: int, cell_px: int) -> np.ndarray:
    img = markers.aruco_marker_image(ARUCO_DICT, marker_id, cell_px)
    return cv2.cvtColor(_with_margin(img, margin_cells, cell_px), cv2.COLOR_GRAY2RGB)


@functools.lru_cache(maxsize=None)
def apriltag_texture(tag_id: int, margin_cells: int, cell_px: int) -> np.ndarray:
    return cv2.cvtColor(_with_margin(markers.apriltag_image(tag_id, cell_px), margin_cells, cell_px), cv2.COLOR_GRAY2RGB)


def aruco_quad(T_parent_marker: np.ndarray, marker_id: int, size: float, margin_cells: int = 1, cell_px: int = 12) -> Quad:
    """A printed ArUco marker (with a white margin) in OpenCV's marker frame:
    x right, y up, front face +z. Texture (0,0) is the TL corner of the sheet."""
    tex = aruco_texture(marker_id, margin_cells, cell_px)
    cells = tex.shape[0] // cell_px - 2 * margin_cells
    full = size * (cells + 2 * margin_cells) / cells
    q = quad_from_pose(T_parent_marker, full, full, tex, f"aruco{marker_id}")
    return q


def apriltag_quad(T_parent_tag: np.ndarray, tag_id: int, size: float, margin_cells: int = 1, cell_px: int = 12) -> Quad:
    """A printed tag36h11 tag in pupil-apriltags' tag frame: z into the tag, so the
    print faces -z; upright it has x to the viewer's left and y up."""
    tex = apriltag_texture(tag_id, margin_cells, cell_px)
    full = size * (8 + 2 * margin_cells) / 8
    R, t = T_parent_tag[:3, :3], T_parent_tag[:3, 3]
    u, v = -R[:, 0], -R[:, 1]  # texture right = tag -x, texture down = tag -y
    origin = t - (u + v) * full / 2
    return Quad(origin, u, v, full, full, tex, True, f"tag{tag_id}")


# -- procedural textures ------------------------------------------------------------
def foliage_texture(rng: np.random.Generator, w: int = 2048, h: int = 1536) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (28, 52, 22)
    for _ in range(int(w * h / 260)):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        a = int(rng.integers(6, 22))
        g = rng.uniform(0.45, 1.25)
        color = tuple(int(min(255, x * g)) for x in (48 + rng.integers(0, 40), 96 + rng.integers(0, 60), 30 + rng.integers(0, 25)))
        cv2.ellipse(img, c, (a, max(2, a // 3)), float(rng.uniform(0, 180)), 0, 360, color, -1, cv2.LINE_AA)
    for _ in range(60):  # branches
        p0 = rng.uniform([0, 0], [w, h])
        p1 = p0 + rng.normal(0, 180, 2)
        cv2.line(img, tuple(map(int, p0)), tuple(map(int, p1)), (70, 52, 36), int(rng.integers(3, 9)), cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.8)


#: ``repeating_foliage``: the wall's texture is this square tile repeated, 8 x 6
#: times over the 2048 x 1536 texture of the 4 x 3 m wall (0.5 m on the wall):
#: the same leaves and branches come back every half metre, as a real row's
#: foliage looks alike everywhere (a trap for place recognition and matching)
FOLIAGE_TILE_PX = 256
FOLIAGE_TILE_M = FOLIAGE_TILE_PX * 4.0 / 2048  # the wall is 4 m over foliage_texture's 2048 px


def foliage_tile(rng: np.random.Generator, size: int = FOLIAGE_TILE_PX) -> np.ndarray:
    """A seamless ``size`` square of foliage_texture's look (its leaves and
    branches per area): every leaf and branch is drawn with its wrapped copies
    and the blur wraps round, so the tile repeats without a seam."""
    T = size
    img = np.zeros((T, T, 3), np.uint8)
    img[:] = (28, 52, 22)
    shifts = [(dx, dy) for dx in (-T, 0, T) for dy in (-T, 0, T)]
    for _ in range(int(T * T / 260)):
        c = (int(rng.integers(0, T)), int(rng.integers(0, T)))
        a = int(rng.integers(6, 22))
        g = rng.uniform(0.45, 1.25)
        color = tuple(int(min(255, x * g)) for x in (48 + rng.integers(0, 40), 96 + rng.integers(0, 60), 30 + rng.integers(0, 25)))
        ang = float(rng.uniform(0, 180))
        for dx, dy in shifts:
            cv2.ellipse(img, (c[0] + dx, c[1] + dy), (a, max(2, a // 3)), ang, 0, 360, color, -1, cv2.LINE_AA)
    for _ in range(max(1, round(60 * T * T / (2048 * 1536)))):  # branches, as dense as foliage_texture's
        p0 = rng.uniform([0, 0], [T, T])
        p1 = p0 + rng.normal(0, 180, 2)
        thick = int(rng.integers(3, 9))
        for dx, dy in shifts:
            cv2.line(img, (int(p0[0]) + dx, int(p0[1]) + dy), (int(p1[0]) + dx, int(p1[1]) + dy), (70, 52, 36), thick, cv2.LINE_AA)
    m = 8
    wrapped = np.pad(img, ((m, m), (m, m), (0, 0)), mode="wrap")
    return np.ascontiguousarray(cv2.GaussianBlur(wrapped, (0, 0), 0.8)[m:-m, m:-m])


def repeating_foliage_texture(tile: np.ndarray, w: int = 2048, h: int = 1536) -> np.ndarray:
    """The wall's texture (``w`` x ``h``, a multiple of the tile) as copies of ``tile``."""
    th, tw = tile.shape[:2]
    if w % tw or h % th:
        raise ValueError(f"a {tw}x{th} tile does not fill a {w}x{h} texture")
    return np.ascontiguousarray(np.tile(tile, (h // th, w // tw, 1)))


def ground_texture(rng: np.random.Generator, w: int = 1200, h: int = 1000) -> np.ndarray:
    base = rng.normal(0, 1, (h // 8, w // 8)).astype(np.float32)
    base = cv2.resize(cv2.GaussianBlur(base, (0, 0), 2.0), (w, h), interpolation=cv2.INTER_CUBIC)
    fine = rng.normal(0, 1, (h, w)).astype(np.float32)
    grass = np.clip(0.5 + 0.25 * base + 0.12 * fine, 0, 1)[..., None]
    soil = np.array([96, 76, 52], np.float32)
    green = np.array([70, 110, 45], np.float32)
    return np.clip(soil * (1 - grass) + green * grass, 0, 255).astype(np.uint8)


def crate_texture(w: int = 256, h: int = 160) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (40, 90, 150)
    for x in range(12, w - 12, 28):
        cv2.rectangle(img, (x, 20), (x + 14, h - 20), (20, 45, 80), -1)
    return img


@functools.lru_cache(maxsize=None)
def flat_texture(rgb: tuple[int, int, int], size: int = 8) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = rgb
    return img


# -- the scene ----------------------------------------------------------------------
@dataclass
class ExternalRig:
    name: str
    camera: PinholeCamera
    T_S_cam: np.ndarray
    tag_id: int
    T_cam_tag: np.ndarray  # the mount: tag pose in the camera frame
    exposure_s: float
    tag_size: float = TAG_SIZE  # edge of the tag's black square (m)

    @property
    def T_S_tag(self) -> np.ndarray:
        return self.T_S_cam @ self.T_cam_tag


@dataclass
class Scene:
    quads: list[Quad]
    apples: list[Sphere]
    T_S_storage: np.ndarray
    box_center: np.ndarray
    box_top_z: float
    rigs: list[ExternalRig]
    tag_quads: list[Quad] = field(default_factory=list)
    #: where the gripper's body goes (nominal points): every external camera frames them
    workspace: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    workspace_center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    #: leaves swaying in the wind in front of the wall (wind.WindLeaves; None: a
    #: still scene). Not in ``quads``: they move, so each renderer draws them at
    #: every instant (wind.WindLeaves.panels(t))
    leaves: object | None = None

    @property
    def T_S_W(self) -> np.ndarray:
        """The world frame (the tag under cam0) in the scene frame."""
        return self.rigs[0].T_S_tag


def _mount_offset(tag_size: float) -> float:
    """How far below the camera the tag's centre hangs: its top edge with the white
    margin 1.5 cm under the lens (14 cm for the 20 cm tag)."""
    return 0.015 + 0.625 * tag_size


def _mount(rng: np.random.Generator | None, tag_size: float = TAG_SIZE) -> np.ndarray:
    """T_cam_tag of a tag fixed below a camera, facing where it looks (so that a
    camera opposite sees it), with a couple of degrees of mounting error (none
    without ``rng``: the nominal mount)."""
    R = np.diag([1.0, -1.0, -1.0])  # tag x = cam x, tag y = cam up, tag z = -cam z
    t = np.array([0.0, _mount_offset(tag_size), 0.02])
    if rng is None:
        return transform_from_rt(R, t)
    R = R @ rotation_about(rng.normal(size=3), np.radians(rng.uniform(1.0, 3.0)))
    return transform_from_rt(R, t + rng.normal(0, 0.003, 3))


def external_camera_model(size: tuple[int, int], rng: np.random.Generator, zoom: float = 1.0) -> PinholeCamera:
    """A webcam-like pinhole: about 85 deg horizontally at ``zoom`` 1, a longer
    lens (with less distortion) for ``zoom`` > 1."""
    w, h = size
    f = WIDE_F * w * zoom * rng.uniform(0.98, 1.02)
    return PinholeCamera(
        width=w,
        height=h,
        fx=f,
        fy=f * rng.uniform(0.998, 1.002),
        cx=w / 2 + rng.normal(0, 0.01 * w),
        cy=h / 2 + rng.normal(0, 0.01 * h),
        dist=(rng.uniform(-0.12, -0.06) / zoom, rng.uniform(0.01, 0.05) / zoom, rng.normal(0, 5e-4), rng.normal(0, 5e-4), 0.0),
    )


def lens_zoom(distance_m: float, width_px: int) -> float:
    """Focal length over the widest lens' for a camera ``distance_m`` from the
    workspace centre: 1 when the cube markers are big enough there, else longer."""
    return max(1.0, MIN_CUBE_PX * distance_m / (0.06 * WIDE_F * width_px))


#: default range of each external camera's distance to the workspace centre (m)
DISTANCE_M = (1.2, 4.0)
_MAX_TRIES = 10000  # 4 cameras need up to ~1500 draws


def _segment_blocked(p: np.ndarray, q: np.ndarray, quads: list[Quad], spheres: list[Sphere]) -> bool:
    """Whether the segment p-q (exclusive of its ends) passes through a quad or a sphere."""
    d = q - p
    for s in quads:
        n = np.cross(s.u, s.v)
        den = float(n @ d)
        if abs(den) < 1e-12:
            continue
        k = float(n @ (s.origin - p)) / den
        if not 1e-6 < k < 1 - 1e-6:
            continue
        x = p + k * d - s.origin
        if 0 <= x @ s.u <= s.su and 0 <= x @ s.v <= s.sv:
            return True
    for sp in spheres:
        k = np.clip((sp.center - p) @ d / (d @ d), 0, 1)
        if np.linalg.norm(p + k * d - sp.center) < sp.radius:
            return True
    return False


def tag_sighting_px(viewer: ExternalRig, T_S_tag: np.ndarray, size: float, quads: list[Quad], spheres: list[Sphere]) -> float:
    """Size in pixels (square root of the area) of a tag's black square in
    ``viewer``'s image, or 0 when it is not wholly inside the central 90 % of the
    image, faces away by more than MAX_TAG_ANGLE_DEG or is hidden by the scene."""
    h = size / 2
    corners = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]]) @ T_S_tag[:3, :3].T + T_S_tag[:3, 3]
    c, eye = T_S_tag[:3, 3], viewer.T_S_cam[:3, 3]
    to_eye = (eye - c) / np.linalg.norm(eye - c)
    if float(-T_S_tag[:3, 2] @ to_eye) < np.cos(np.radians(MAX_TAG_ANGLE_DEG)):  # the print faces -z
        return 0.0
    T_C_S = invert(viewer.T_S_cam)
    uv, ok = viewer.camera.project(corners @ T_C_S[:3, :3].T + T_C_S[:3, 3])
    w, hh = viewer.camera.width, viewer.camera.height
    if not ok.all() or not ((uv[:, 0] > 0.05 * w) & (uv[:, 0] < 0.95 * w) & (uv[:, 1] > 0.05 * hh) & (uv[:, 1] < 0.95 * hh)).all():
        return 0.0
    # the detector needs the white margin too: nothing may cross the printed
    # sheet's corners, edge middles or centre (a little outside them)
    g = 0.7 * size
    sheet = np.array([[i * g, j * g, 0] for i in (-1, 0, 1) for j in (-1, 0, 1)]) @ T_S_tag[:3, :3].T + T_S_tag[:3, 3]
    if any(_segment_blocked(eye, x, quads, spheres) for x in sheet):
        return 0.0
    x, y = uv[:, 0], uv[:, 1]
    return float(np.sqrt(0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1))))


def _blockers(scene_quads: list[Quad], tag_quads: list[Quad], viewer: int, target: int) -> list[Quad]:
    """What may hide tag ``target`` from camera ``viewer``: the scene and the other tags' plates."""
    own = (f"tag{viewer}", f"plate{viewer}", f"tag{target}", f"plate{target}")
    return scene_quads + [q for q in tag_quads if q.name not in own]


def _tag_quads(rig: ExternalRig) -> list[Quad]:
    """The tag under a camera and its white backing plate, a little behind it, facing the same way."""
    Tb = rig.T_S_tag.copy()
    Tb[:3, :3] = Tb[:3, :3] @ np.diag([-1.0, 1.0, -1.0])
    Tb[:3, 3] += rig.T_S_tag[:3, 2] * 0.003
    plate = 1.5 * rig.tag_size
    return [apriltag_quad(rig.T_S_tag, rig.tag_id, rig.tag_size), quad_from_pose(Tb, plate, plate, flat_texture((235, 235, 230)), f"plate{rig.tag_id}")]


#: each camera's role: high or low, the low camera it pairs with (a high one
#: stands across the workspace from it), and the cameras whose tags it must see.
#: cam0 high and cam1 low face each other across the workspace; a third camera
#: is another high one across from cam1 (cam1 sees both tags); a fourth is a low
#: one on the other side, across from cam2, making a second pair, tied to the
#: first by the two high cameras, which face each other over the workspace.
_ROLES = {
    2: [("high", 1, (1,)), ("low", 1, (0,))],
    3: [("high", 1, (1,)), ("low", 1, (0, 2)), ("high", 1, (1,))],
    4: [("high", 1, (1,)), ("low", 1, (0, 2, 3)), ("high", 1, (1,)), ("high", 1, (1,))],
}


def _draw_eyes(rng: np.random.Generator, n: int, C: np.ndarray, dist: tuple[float, float]) -> list[np.ndarray] | None:
    """Camera centres round the workspace centre C, each ``dist`` from it (see
    _ROLES). A low camera (0.28-0.7 m) stands at the foot of the trees or in the
    alley, to one side of the workspace along the row, looking up at it. A high
    one (1.5-3 m) stands across the workspace from its low camera, so that each
    sees the other's tag beyond the workspace: up to 70 deg round from straight
    across (more often towards the picker's back than the trees) and up to 25
    deg higher. None: the draw does not fit the orchard."""
    side = float(rng.choice([-1.0, 1.0]))
    eyes: dict[int, np.ndarray] = {}
    spread: list[float] = []
    order = sorted(range(n), key=lambda i: (_ROLES[n][i][0] != "low", i))  # the low cameras first, cam1 first of them
    for i in order:
        kind, low, _ = _ROLES[n][i]
        for _ in range(100):  # redraw a camera that does not fit the orchard
            # near high cameras fail the checks more often (the workspace fills
            # their view): drawn more often, so that the layouts kept spread
            u = rng.uniform()
            d = dist[0] + (dist[1] - dist[0]) * (u if kind == "low" else u**1.8)
            if kind == "low" and i == 1:
                z, y = rng.uniform(0.28, 0.70), rng.uniform(-0.30, WALL_Y - 0.12)
                h2 = d * d - (z - C[2]) ** 2 - (y - C[1]) ** 2
                if h2 >= 0.25:
                    eyes[i] = np.array([C[0] + side * np.sqrt(h2), y, z])
                    break
            elif kind == "low":
                # the second low camera: across the workspace from cam1, within
                # 30 deg, so that the two low ones see each other's tags
                z = rng.uniform(0.28, 0.70)
                h2 = d * d - (z - C[2]) ** 2
                v = C - eyes[1]
                az = np.arctan2(v[1], v[0]) + np.radians(rng.uniform(-30.0, 30.0))
                e = np.array([C[0] + np.sqrt(max(h2, 0)) * np.cos(az), C[1] + np.sqrt(max(h2, 0)) * np.sin(az), z])
                if h2 >= 0.25 and -0.30 <= e[1] <= WALL_Y - 0.12:
                    eyes[i] = e
                    break
            else:
                v = C - eyes[low]  # straight across, beyond the workspace
                az = np.arctan2(v[1], v[0]) - np.sign(v[0]) * np.radians(rng.uniform(-25.0, 70.0))
                el = np.arctan2(v[2], np.hypot(v[0], v[1])) + np.radians(rng.uniform(-5.0, 25.0))
                e = C + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
                if not 1.5 <= e[2] <= 3.0 or e[1] > WALL_Y - 0.15:
                    continue
                if any(abs(az - a) < np.radians(20) for a in spread):
                    continue  # two high cameras across from one low one: keep them apart
                spread.append(az)
                eyes[i] = e
                break
        else:
            return None
    return [eyes[i] for i in range(n)]


def _aim(rng: np.random.Generator, eye: np.ndarray, points: np.ndarray, cam: PinholeCamera, C: np.ndarray) -> np.ndarray | None:
    """T_S_cam of a level camera at ``eye`` whose view holds every point, aimed at
    a random place within the slack the points leave (None: they do not fit)."""
    T0 = look_at(eye, C, np.array([0.0, 0.0, 1.0]))
    pc = (points - eye) @ T0[:3, :3]
    if (pc[:, 2] <= 0.1).any():
        return None
    ax = np.arctan2(pc[:, 0], pc[:, 2])
    ay = np.arctan2(pc[:, 1], np.hypot(pc[:, 0], pc[:, 2]))
    half_x = np.arctan(0.43 * cam.width / cam.fx)  # central 86 %: room for the level constraint and the mounts
    half_y = np.arctan(0.43 * cam.height / cam.fy)
    slack_x, slack_y = 2 * half_x - np.ptp(ax), 2 * half_y - np.ptp(ay)
    if slack_x < 0 or slack_y < 0:
        return None
    yaw = (ax.max() + ax.min()) / 2 + rng.uniform(-0.25, 0.25) * slack_x
    pitch = (ay.max() + ay.min()) / 2 + rng.uniform(-0.25, 0.25) * slack_y
    d = T0[:3, :3] @ np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    return look_at(eye, eye + d, np.array([0.0, 0.0, 1.0]))


def _clear_of_workspace(viewer: ExternalRig, T_S_tag: np.ndarray, size: float, points: np.ndarray, grow: float = 0.03) -> bool:
    """Whether a tag is seen beside the workspace (outside the convex hull of its
    points in the image, with a margin) rather than through it, where the
    gripper and the picker's arm would hide it half of the time."""
    T_C_S = invert(viewer.T_S_cam)
    uv, _ = viewer.camera.project(points @ T_C_S[:3, :3].T + T_C_S[:3, 3])
    hull = cv2.convexHull(uv.astype(np.float32))
    h = 0.625 * size  # the printed sheet
    sheet = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0], [0, 0, 0]]) @ T_S_tag[:3, :3].T + T_S_tag[:3, 3]
    st, _ = viewer.camera.project(sheet @ T_C_S[:3, :3].T + T_C_S[:3, 3])
    g = grow * viewer.camera.width
    return all(cv2.pointPolygonTest(hull, (float(x), float(y)), True) < -g for x, y in st)


def _frames(rig: ExternalRig, points: np.ndarray, quads: list[Quad], margin: float = 0.06) -> bool:
    """Whether every point is inside the image (with a margin) and not hidden by the scene."""
    T_C_S = invert(rig.T_S_cam)
    uv, ok = rig.camera.project(points @ T_C_S[:3, :3].T + T_C_S[:3, 3])
    w, h = rig.camera.width, rig.camera.height
    if not (ok.all() and ((uv[:, 0] > margin * w) & (uv[:, 0] < (1 - margin) * w) & (uv[:, 1] > margin * h) & (uv[:, 1] < (1 - margin) * h)).all()):
        return False
    return not any(_segment_blocked(rig.T_S_cam[:3, 3], x, quads, []) for x in points)


def _sight_graph_ok(seen: dict[tuple[str, str], bool], names: list[str]) -> bool:
    """Every camera sees another's tag, every tag is seen, and all are linked to cam0."""
    if not all(any(seen[(a, b)] for b in names if b != a) for a in names):
        return False
    if not all(any(seen[(b, a)] for b in names if b != a) for a in names):
        return False  # calibrate-rig needs each tag seen by someone
    reach, todo = {names[0]}, [names[0]]
    while todo:
        a = todo.pop()
        for b in names:
            if b not in reach and (seen[(a, b)] or seen[(b, a)]):
                reach.add(b)
                todo.append(b)
    return reach == set(names)


def _external_rigs(rng: np.random.Generator, n: int, size: tuple[int, int], dist: tuple[float, float],
                   workspace: np.ndarray, C: np.ndarray, quads: list[Quad], apples: list[Sphere]) -> tuple[list[ExternalRig], list[Quad]]:
    """Draw camera layouts until one frames the workspace in every camera and ties
    every camera into the rig through the tags (rejection sampling: deterministic
    for a seed)."""
    # the gripper's body reaches ~20 cm above the nominal camera points (the
    # marker cube) and the hand ~10 cm below: a camera frames most of it (the
    # points themselves) and keeps the tags it needs clear of all of it
    body = np.vstack([workspace + [0, 0, 0.20], workspace + [0, 0, -0.10]])
    for _ in range(_MAX_TRIES):
        eyes = _draw_eyes(rng, n, C, dist)
        if eyes is None:
            continue
        if any(np.linalg.norm(workspace - e, axis=1).min() < 0.6 for e in eyes):
            continue  # in the picker's way
        if any(np.linalg.norm(a - b) < 0.6 for k, a in enumerate(eyes) for b in eyes[:k]):
            continue
        cams = [external_camera_model(size, rng, lens_zoom(float(np.linalg.norm(e - C)), size[0])) for e in eyes]
        # each camera frames the tags of its partners (they hang ~0.2 m below the lenses)
        below = np.array([0.0, 0.0, -0.2])
        rigs, ok = [], True
        for i, (e, cam) in enumerate(zip(eyes, cams)):
            partners = [eyes[k] + below for k in _ROLES[n][i][2]]
            T = _aim(rng, e, np.vstack([workspace, *partners]), cam, C)
            if T is None:
                ok = False
                break
            rigs.append(ExternalRig(f"cam{i}", cam, T, i, _mount(None), rng.uniform(1 / 250, 1 / 120)))
        if not ok:
            continue
        # each tag: the smallest print that every camera with it in view sees well
        # enough, or failing that the smallest that some camera sees well enough
        for j, r in enumerate(rigs):
            fits = []
            for s in TAG_PRINT_SIZES:
                r.tag_size, r.T_cam_tag = s, _mount(None, s)
                px = [tag_sighting_px(a, r.T_S_tag, s, quads, apples) for a in rigs if a is not r]
                px = [x for x in px if x > 0]
                fits.append((bool(px) and min(px) >= MIN_TAG_PX, bool(px) and max(px) >= MIN_TAG_PX))
            pick = next((k for k, f in enumerate(fits) if f[0]), next((k for k, f in enumerate(fits) if f[1]), 0))
            r.tag_size = TAG_PRINT_SIZES[pick]
        for r in rigs:
            r.T_cam_tag = _mount(rng, r.tag_size)
        tag_quads = [q for r in rigs for q in _tag_quads(r)]
        if min(q.corners()[:, 2].min() for q in tag_quads) < 0.0:
            continue  # a big tag under a low camera would reach into the ground
        if not all(_frames(r, workspace, quads) for r in rigs):
            continue
        names = [r.name for r in rigs]
        seen = {(a.name, b.name): tag_sighting_px(a, b.T_S_tag, b.tag_size, _blockers(quads, tag_quads, a.tag_id, b.tag_id), apples) >= MIN_TAG_PX
                and _clear_of_workspace(a, b.T_S_tag, b.tag_size, body)
                for a in rigs for b in rigs if a is not b}
        if _sight_graph_ok(seen, names):
            return rigs, tag_quads
    raise RuntimeError(f"no layout of {n} external cameras at {dist[0]}-{dist[1]} m fits the scene")


#: external cameras the layout knows how to place (_ROLES)
MAX_EXTERNAL = 4


def build_scene(rng: np.random.Generator, n_apples: int, external_size: tuple[int, int], n_external: int,
                distance_m: tuple[float, float] = DISTANCE_M, repeating_foliage: bool = False) -> Scene:
    """The orchard, the crate, the apples and ``n_external`` cameras, each
    ``distance_m`` from the workspace centre (drawn per camera).

    ``repeating_foliage``: the wall's texture is one FOLIAGE_TILE_PX tile
    repeated. The tile is drawn from a child of ``rng`` (``rng.spawn``), which
    leaves ``rng``'s own draws alone: everything else in the scene (and in the
    session) is what the same seed gives without it."""
    if n_external > MAX_EXTERNAL:
        raise ValueError(f"the simulator places at most {MAX_EXTERNAL} external cameras")
    X, Y, Z = np.eye(3)
    quads: list[Quad] = []
    # Orchard wall and ground; the row goes on, mirrored, for cameras far along it.
    foliage, ground = foliage_texture(rng), ground_texture(rng)
    if repeating_foliage:
        foliage = repeating_foliage_texture(foliage_tile(rng.spawn(1)[0]), foliage.shape[1], foliage.shape[0])
    quads.append(Quad(np.array([-2.0, WALL_Y, 3.0]), X, -Z, 4.0, 3.0, foliage, True, "wall"))
    quads.append(Quad(np.array([-3.0, WALL_Y, 0.0]), X, -Y, 6.0, 5.0, ground, True, "ground"))
    foliage_m, ground_m = np.ascontiguousarray(foliage[:, ::-1]), np.ascontiguousarray(ground[:, ::-1])
    for x0 in (-6.0, 2.0):
        quads.append(Quad(np.array([x0, WALL_Y, 3.0]), X, -Z, 4.0, 3.0, foliage_m, True, "wall_row"))
    for x0 in (-9.0, 3.0):
        quads.append(Quad(np.array([x0, WALL_Y, 0.0]), X, -Y, 6.0, 5.0, ground_m, True, "ground_row"))
    # Storage: a crate on a stand, the storage marker on a board behind it.
    box_c = np.array([0.75, 0.35]) + rng.normal(0, 0.02, 2)
    stand_z, bw, bd, bh = 0.55, 0.40, 0.30, 0.25
    top_z = stand_z + bh
    quads.append(Quad(np.array([box_c[0] - 0.40, box_c[1] + 0.35, stand_z]), X, -Y, 0.80, 0.65, flat_texture((120, 95, 70)), True, "stand"))
    ct = crate_texture()
    x0, x1, y0, y1 = box_c[0] - bw / 2, box_c[0] + bw / 2, box_c[1] - bd / 2, box_c[1] + bd / 2
    for o, u, su in [((x0, y0, top_z), X, bw), ((x1, y1, top_z), -X, bw), ((x0, y1, top_z), -Y, bd), ((x1, y0, top_z), Y, bd)]:
        quads.append(Quad(np.array(o, float), u, -Z, su, bh, ct, False, "crate"))
    quads.append(Quad(np.array([x0, y1, stand_z + 0.02]), X, -Y, bw, bd, flat_texture((25, 55, 95)), True, "crate_floor"))
    tilt = np.radians(rng.uniform(20, 30))
    n = np.array([0.0, -np.cos(tilt), np.sin(tilt)])
    xm = X
    ym = np.cross(n, xm)
    # On a post just behind the crate: when the picker looks into the crate the
    # marker sits some 20 deg above the optical axis, clear of the fingers, and
    # about 45 cm away. Nearer and off-axis, the fisheye bends its edges too
    # much for ArUco's square test (see docs/simulator.md).
    storage_c = np.array([box_c[0], y1 + 0.12, top_z + 0.12])
    T_S_storage = transform_from_rt(np.stack([xm, ym, n], axis=1), storage_c)
    board = transform_from_rt(T_S_storage[:3, :3], storage_c - 0.004 * n)
    quads.append(quad_from_pose(board, 0.26, 0.24, flat_texture((200, 190, 170)), "board", one_sided=False))
    post = np.array([box_c[0] - 0.015, y1 + 0.13, stand_z])
    quads.append(Quad(post + np.array([0, 0, top_z + 0.09 - stand_z]), X, -Z, 0.03, top_z + 0.09 - stand_z, flat_texture((90, 70, 50)), False, "post"))
    quads.append(aruco_quad(T_S_storage, STORAGE_ID, STORAGE_SIZE))
    # Apples hanging in the foliage, far enough apart to be told apart.
    apples: list[Sphere] = []
    while len(apples) < n_apples:
        r = rng.uniform(0.031, 0.036)
        c = np.array([rng.uniform(-0.60, 0.10), WALL_Y - 0.6 * r, rng.uniform(1.05, 1.50)])
        if all(np.linalg.norm(c - a.center) > 0.22 for a in apples):
            red = rng.uniform(0.75, 1.0)
            apples.append(Sphere(c, r, np.array([200 * red, 40 + 50 * (1 - red), 30.0])))
    # Where the gripper's body goes: before each apple (identify, grasp), over
    # the crate and leaving it (motion.py's nominal poses, the camera some 17 cm
    # behind the fingertips).
    crate = np.array([box_c[0], box_c[1], top_z])
    workspace = np.array(
        [a.center + d for a in apples for d in ([0, -0.47, 0], [0, -0.17, 0])]
        + [crate + [0, -0.12, 0.25], crate + [-0.40, -0.20, 0.55]]
    )
    C = 0.5 * (np.mean([a.center for a in apples], axis=0) + crate)
    # External cameras, each over its tag.
    rigs, tag_quads = _external_rigs(rng, n_external, external_size, distance_m, workspace, C, quads, apples)
    return Scene(quads, apples, T_S_storage, np.array([box_c[0], box_c[1]]), top_z, rigs, tag_quads, workspace, C)


# -- the gripper, in the on-board camera frame C -------------------------------------
def finger_marker_poses(width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """T_C_marker of the left (id 0) and right (id 1) finger markers at a jaw gap
    of ``width_m``; both face the camera centre."""
    out = []
    for sign in (-1.0, 1.0):
        c = np.array([sign * (width_m / 2 + FINGER_MARKER_OFFSET), FINGER_Y, FINGER_DEPTH])
        z = -c / np.linalg.norm(c)
        x = np.array([1.0, 0.0, 0.0]) - z * z[0]
        x /= np.linalg.norm(x)
        out.append(transform_from_rt(np.stack([x, np.cross(z, x), z], axis=1), c))
    return out[0], out[1]


@dataclass(frozen=True)
class BodyMarkerSpec:
    id: int
    size: float
    group: str
    T_C_marker: np.ndarray


def body_markers() -> list[BodyMarkerSpec]:
    """UMI's four 60 mm cube markers (ids 2-5) on a cube above and behind the
    camera, plus four 45 mm markers on two lateral pieces (ids 20-23)."""
    X, Y, Z = np.eye(3)
    cube_c, half = np.array([0.0, -0.09, -0.06]), 0.04

    def face(normal, xm, center, mid, size, group):
        ym = np.cross(normal, xm)
        return BodyMarkerSpec(mid, size, group, transform_from_rt(np.stack([xm, ym, normal], axis=1), center))

    specs = [
        face(-Y, X, cube_c - Y * half, 2, 0.06, "cube"),
        face(-X, -Z, cube_c - X * half, 3, 0.06, "cube"),
        face(X, Z, cube_c + X * half, 4, 0.06, "cube"),
        face(-Z, -X, cube_c - Z * half, 5, 0.06, "cube"),
    ]
    # each lateral piece is an L bracket: a plate facing outwards and one facing down
    for sign, mid_out, mid_down in ((-1, 20, 22), (1, 21, 23)):
        specs.append(face(sign * X, -sign * Z, np.array([sign * 0.1225, 0.0, -0.07]), mid_out, LATERAL_SIZE, "lateral"))
        specs.append(face(Y, X, np.array([sign * 0.09, 0.0375, -0.07]), mid_down, LATERAL_SIZE, "lateral"))
    return specs


#: The gripper housing at the bottom of the on-board image, in UMI's canonical
#: coordinates (pixels / image height, origin at the image centre). The session
#: masks it out of marker detection.
HOUSING_POLYGON = [(-0.70, 0.17), (-0.42, 0.25), (-0.16, 0.355), (0.16, 0.355), (0.42, 0.25), (0.70, 0.17), (0.70, 0.52), (-0.70, 0.52)]


def rig_visibility(scene: Scene) -> dict[tuple[str, str], bool]:
    """Whether each camera sees each other camera's tag: wholly in its image,
    facing it, not hidden by the scene and at least MIN_TAG_PX wide (a layout check)."""
    return {
        (a.name, b.name): tag_sighting_px(a, b.T_S_tag, b.tag_size, _blockers(scene.quads, scene.tag_quads, a.tag_id, b.tag_id), scene.apples) >= MIN_TAG_PX
        for a in scene.rigs
        for b in scene.rigs
        if a is not b
    }


def tag_sightings_px(scene: Scene) -> dict[tuple[str, str], float]:
    """The tag of each camera as each other camera sees it: its black square's
    mean edge in pixels (0: not in view, facing away or hidden)."""
    return {
        (a.name, b.name): tag_sighting_px(a, b.T_S_tag, b.tag_size, _blockers(scene.quads, scene.tag_quads, a.tag_id, b.tag_id), scene.apples)
        for a in scene.rigs
        for b in scene.rigs
        if a is not b
    }


def body_markers_facing(rig: ExternalRig, p_S_C: np.ndarray, R_S_C: np.ndarray, max_angle_deg: float = 60.0,
                        min_px: float = 12.0) -> np.ndarray:
    """(N,) how many body markers face ``rig``'s camera at each of N on-board camera
    poses: within ``max_angle_deg`` of facing it, inside its image and at least
    ``min_px`` wide (geometry only: no occlusion by the hand or the gripper)."""
    specs = body_markers()
    T_C_S = invert(rig.T_S_cam)
    eye = rig.T_S_cam[:3, 3]
    out = np.zeros(len(p_S_C), int)
    cam = rig.camera
    for m in specs:
        c = np.einsum("nij,j->ni", R_S_C, m.T_C_marker[:3, 3]) + p_S_C
        n = np.einsum("nij,j->ni", R_S_C, m.T_C_marker[:3, 2])
        to_eye = eye - c
        dist = np.linalg.norm(to_eye, axis=1)
        facing = np.einsum("ni,ni->n", n, to_eye) / dist > np.cos(np.radians(max_angle_deg))
        uv, ok = cam.project(c @ T_C_S[:3, :3].T + T_C_S[:3, 3])
        inside = ok & (uv[:, 0] > 0) & (uv[:, 0] < cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height)
        big = cam.fx * m.size / dist >= min_px
        out += facing & inside & big
    return out
