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

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the front face (towards a viewer who sees the texture upright)."""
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

    @property
    def T_S_W(self) -> np.ndarray:
        """The world frame (the tag under cam0) in the scene frame."""
        return self.rigs[0].T_S_tag


def _mount(rng: np.random.Generator) -> np.ndarray:
    """T_cam_tag of a tag fixed 14 cm below a camera, facing where it looks (so that
    a camera opposite sees it), with a couple of degrees of mounting error."""
    R = np.diag([1.0, -1.0, -1.0])  # tag x = cam x, tag y = cam up, tag z = -cam z
    R = R @ rotation_about(rng.normal(size=3), np.radians(rng.uniform(1.0, 3.0)))
    return transform_from_rt(R, np.array([0.0, 0.14, 0.02]) + rng.normal(0, 0.003, 3))


def external_camera_model(size: tuple[int, int], rng: np.random.Generator) -> PinholeCamera:
    w, h = size
    f = 0.55 * w * rng.uniform(0.98, 1.02)  # about 85 deg horizontal field of view
    return PinholeCamera(
        width=w,
        height=h,
        fx=f,
        fy=f * rng.uniform(0.998, 1.002),
        cx=w / 2 + rng.normal(0, 0.01 * w),
        cy=h / 2 + rng.normal(0, 0.01 * h),
        dist=(rng.uniform(-0.12, -0.06), rng.uniform(0.01, 0.05), rng.normal(0, 5e-4), rng.normal(0, 5e-4), 0.0),
    )


#: (position, target) of each external camera in S: cam0 high looking down at the
#: workspace, cam1 low near the wall foot looking up, cam2 (optional) high on the left.
RIG_LAYOUT = [
    (np.array([0.15, -0.25, 2.05]), np.array([0.12, 0.55, 0.75])),
    (np.array([0.10, 0.85, 0.30]), np.array([0.12, 0.05, 1.55])),
    (np.array([-0.75, -0.20, 1.90]), np.array([0.10, 0.55, 0.85])),
    (np.array([1.20, -0.15, 1.85]), np.array([0.10, 0.55, 0.85])),
]


def build_scene(rng: np.random.Generator, n_apples: int, external_size: tuple[int, int], n_external: int) -> Scene:
    if n_external > len(RIG_LAYOUT):
        raise ValueError(f"the simulator places at most {len(RIG_LAYOUT)} external cameras")
    X, Y, Z = np.eye(3)
    quads: list[Quad] = []
    # Orchard wall and ground.
    quads.append(Quad(np.array([-2.0, WALL_Y, 3.0]), X, -Z, 4.0, 3.0, foliage_texture(rng), True, "wall"))
    quads.append(Quad(np.array([-3.0, WALL_Y, 0.0]), X, -Y, 6.0, 5.0, ground_texture(rng), True, "ground"))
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
    # External cameras, each over its tag.
    rigs: list[ExternalRig] = []
    tag_quads: list[Quad] = []
    for i in range(n_external):
        eye, target = RIG_LAYOUT[i]
        eye = eye + rng.normal(0, 0.03, 3)
        T = look_at(eye, target + rng.normal(0, 0.03, 3), Z)
        rig = ExternalRig(f"cam{i}", external_camera_model(external_size, rng), T, i, _mount(rng), rng.uniform(1 / 250, 1 / 120))
        rigs.append(rig)
        tag_quads.append(apriltag_quad(rig.T_S_tag, rig.tag_id, TAG_SIZE))
        # The white backing plate of the tag, a little behind it, facing the same way.
        Tb = rig.T_S_tag.copy()
        Tb[:3, :3] = Tb[:3, :3] @ np.diag([-1.0, 1.0, -1.0])
        Tb[:3, 3] += rig.T_S_tag[:3, 2] * 0.003
        tag_quads.append(quad_from_pose(Tb, 0.30, 0.30, flat_texture((235, 235, 230)), f"plate{i}"))
    return Scene(quads, apples, T_S_storage, np.array([box_c[0], box_c[1]]), top_z, rigs, tag_quads)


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
    """Whether each camera's image holds each other camera's tag centre (a layout check)."""
    out = {}
    for a in scene.rigs:
        for b in scene.rigs:
            if a is b:
                continue
            p = (invert(a.T_S_cam) @ np.append(b.T_S_tag[:3, 3], 1))[:3]
            uv, ok = a.camera.project(p[None])
            u, v = uv[0]
            out[(a.name, b.name)] = bool(ok[0] and 0.05 * a.camera.width < u < 0.95 * a.camera.width and 0.05 * a.camera.height < v < 0.95 * a.camera.height)
    return out
