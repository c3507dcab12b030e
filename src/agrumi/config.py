"""The session configuration: one pydantic model of ``session.yaml``.

Every field is documented in docs/session-format.md. Paths are relative to the
session folder. Loading never repairs anything: an unknown key, a missing file or
a wrong shape raises ``ConfigError`` with one line naming the file and the field.
The one leniency: ``load_session(needs=...)`` lets a stage past the PLACEHOLDER
values ``agrumi init`` wrote in fields it does not read (stand-ins, named in
``Session.placeholders``).
"""

from __future__ import annotations

import os

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from .errors import ConfigError

FORMAT_VERSION = 1
DEFAULT_TASK = "harvest the apple and place it in the box"

#: ArUco dictionaries OpenCV predefines (a choice, so the error lists them).
ArucoDictionary = Literal[
    "DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000",
    "DICT_5X5_50", "DICT_5X5_100", "DICT_5X5_250", "DICT_5X5_1000",
    "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
    "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000",
    "DICT_ARUCO_ORIGINAL", "DICT_ARUCO_MIP_36h12",
]  # fmt: skip


def _existing_file(value: str, info: ValidationInfo) -> str:
    """A path relative to the session folder that must name an existing file."""
    ctx = info.context or {}
    root = ctx.get("root")
    if ctx.get("placeholders_ok") and _is_placeholder(value):
        return value  # load_session(needs=...): a file the stage does not read
    if root is not None:
        try:
            found = (Path(root) / value).is_file()
        except OSError as e:  # e.g. a name too long for the file system
            raise ValueError(f"not a usable path: '{value[:80]}...' ({e.strerror or e})") from None
        if not found:
            raise ValueError(f"file not found: '{value}' (expected a path relative to the session folder {root}, or absolute)")
    return value


def _is_placeholder(value: object) -> bool:
    """A value ``agrumi init`` left for the user to fill in."""
    return isinstance(value, str) and value.startswith("PLACEHOLDER")


InputFile = Annotated[str, AfterValidator(_existing_file)]
Vec3 = tuple[float, float, float]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Transform(Strict):
    """A rigid transform ``T_a_b`` (pose of frame b in frame a), written either as
    ``translation`` + ``rotation_xyzw`` or as a 4x4 row-major ``matrix``."""

    translation: Vec3 | None = None
    rotation_xyzw: tuple[float, float, float, float] | None = None
    matrix: tuple[tuple[float, float, float, float], ...] | None = None

    @model_validator(mode="after")
    def _one_form(self) -> "Transform":
        if self.matrix is not None:
            if self.translation is not None or self.rotation_xyzw is not None:
                raise ValueError("give either 'matrix' or 'translation' + 'rotation_xyzw', not both")
            M = np.asarray(self.matrix, dtype=float)
            if M.shape != (4, 4):
                raise ValueError(f"'matrix' must be 4x4, got {len(self.matrix)} rows")
            R = M[:3, :3]
            if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
                raise ValueError("'matrix' rotation block is not a rotation (R^T R != I or det < 0)")
            if not np.allclose(M[3], [0, 0, 0, 1]):
                raise ValueError("'matrix' last row must be [0, 0, 0, 1]")
        else:
            if self.translation is None or self.rotation_xyzw is None:
                raise ValueError("give 'translation' [x, y, z] and 'rotation_xyzw' [qx, qy, qz, qw], or 'matrix'")
            n = float(np.linalg.norm(self.rotation_xyzw))
            if abs(n - 1.0) > 1e-6:
                raise ValueError(f"'rotation_xyzw' must be a unit quaternion, its norm is {n:.9f}")
        return self

    def as_matrix(self) -> np.ndarray:
        """(4,4) float array."""
        if self.matrix is not None:
            return np.asarray(self.matrix, dtype=float)
        from .geometry import transform_from_pose

        return transform_from_pose(np.asarray(self.translation), np.asarray(self.rotation_xyzw))

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Transform":
        from .geometry import pose_from_transform

        t, q = pose_from_transform(np.asarray(T, float))
        return cls(translation=tuple(map(float, t)), rotation_xyzw=tuple(map(float, q)))


class ImuNoise(Strict):
    """Continuous-time noise densities (Kalibr/ORB-SLAM3 convention). Defaults are
    UMI's GoPro values from its ORB-SLAM3 settings."""

    gyro_noise_density: float = Field(1.5e-3, gt=0, description="rad/s/sqrt(Hz)")
    accel_noise_density: float = Field(1.7e-2, gt=0, description="m/s^2/sqrt(Hz)")
    gyro_random_walk: float = Field(5.0e-5, gt=0, description="rad/s^2/sqrt(Hz)")
    accel_random_walk: float = Field(5.5e-3, gt=0, description="m/s^3/sqrt(Hz)")


class Imu(Strict):
    source: Literal["json", "gpmf"] = Field(description="imu_data.json file, or the GPMF track of the on-board MP4")
    path: InputFile | None = None
    rate_hz: float = Field(200.0, gt=0, description="nominal accelerometer/gyroscope rate")
    T_imu_cam: Transform
    time_offset_s: float = Field(0.0, description="t_imu = t_cam + time_offset_s (Kalibr's timeshift_cam_imu)")
    noise: ImuNoise = ImuNoise()

    @model_validator(mode="after")
    def _path_for_json(self) -> "Imu":
        if self.source == "json" and self.path is None:
            raise ValueError("source 'json' needs 'path' to an imu_data.json")
        return self


class Onboard(Strict):
    video: InputFile
    intrinsics: InputFile = Field(description="OpenImuCameraCalibrator FISHEYE JSON, at any resolution")
    imu: Imu
    #: A short clip of the gripper opening fully and closing fully (UMI's gripper
    #: calibration video); without it the width is calibrated from the demo itself.
    gripper_calibration: InputFile | None = None
    #: Polygons to ignore when detecting markers, in UMI's canonical coordinates
    #: (pixels divided by the image height, origin at the image centre).
    mask_polygons: list[list[tuple[float, float]]] = []


class Marker(Strict):
    id: int = Field(ge=0)
    size_m: float = Field(gt=0, description="black-square edge length in metres")


class BodyMarker(Marker):
    group: Literal["cube", "lateral"]
    T_cam_marker: Transform


class Gripper(Strict):
    dictionary: ArucoDictionary = "DICT_4X4_50"
    left_finger: Marker = Marker(id=0, size_m=0.016)
    right_finger: Marker = Marker(id=1, size_m=0.016)
    finger_nominal_depth_m: float = Field(0.072, gt=0, description="UMI get_gripper_width nominal_z")
    finger_depth_tolerance_m: float = Field(0.008, gt=0, description="UMI get_gripper_width z_tolerance")
    body_markers: list[BodyMarker] = []
    tcp_offset_m: Vec3 = Field(description="TCP position in the on-board camera frame")


class TagMount(Strict):
    id: int = Field(ge=0)
    size_m: float = Field(gt=0, description="tag36h11 black-border edge length in metres")
    T_tag_cam: Transform


class ExternalCamera(Strict):
    video: InputFile
    intrinsics: InputFile = Field(description="pinhole + OpenCV distortion JSON")
    tag: TagMount


class Thresholds(Strict):
    max_gripper_width_m: float = Field(gt=0)
    max_fruit_size_m: float = Field(gt=0)
    storage_leave_distance_m: float = Field(gt=0)

    @model_validator(mode="after")
    def _sizes(self) -> "Thresholds":
        if self.max_fruit_size_m >= self.max_gripper_width_m:
            raise ValueError(
                f"max_fruit_size_m ({self.max_fruit_size_m}) must be smaller than "
                f"max_gripper_width_m ({self.max_gripper_width_m})"
            )
        return self


class Segmentation(Strict):
    """How ``agrumi segment`` turns the signals into task samples."""

    distance_from: Literal["camera", "tcp"] = Field("camera", description="storage distance from the camera centre or the TCP")
    release_fraction: float = Field(0.5, gt=0, lt=1, description="release: width above max_fruit + f (max_gripper - max_fruit)")
    min_state_s: float = Field(0.15, gt=0, description="a grasp, release or leave must hold this long")
    max_gap_s: float = Field(0.5, gt=0, description="missed detections bridged up to this long")


class GroundTruth(Strict):
    trajectory: InputFile | None = None
    events: InputFile | None = None
    rig: InputFile | None = None
    gripper_width: InputFile | None = None
    imu: InputFile | None = None


class SessionConfig(Strict):
    format_version: Literal[1] = FORMAT_VERSION
    name: str = "session"
    task: str = DEFAULT_TASK
    onboard: Onboard
    gripper: Gripper
    storage_marker: Marker
    external_cameras: dict[str, ExternalCamera]
    thresholds: Thresholds
    segmentation: Segmentation = Segmentation()
    groundtruth: GroundTruth | None = None
    output_dir: str = "output"

    @field_validator("external_cameras")
    @classmethod
    def _camera_names(cls, cams: dict[str, ExternalCamera]) -> dict[str, ExternalCamera]:
        # none is an on-board-only session (segment; evaluate other trajectories)
        if cams and "cam0" not in cams:
            raise ValueError("needs a camera named 'cam0': the tag under it defines the world frame")
        for name in cams:
            if not (name.startswith("cam") and name[3:].isdigit()):
                raise ValueError(f"camera name '{name}' must be cam0, cam1, ...")
        tag_ids = [c.tag.id for c in cams.values()]
        if len(set(tag_ids)) != len(tag_ids):
            raise ValueError(f"tag ids must differ between cameras, got {tag_ids}")
        return cams

    @model_validator(mode="after")
    def _unique_marker_ids(self) -> "SessionConfig":
        seen: dict[int, str] = {}
        named = [("gripper.left_finger", self.gripper.left_finger.id), ("gripper.right_finger", self.gripper.right_finger.id)]
        named += [(f"gripper.body_markers[{i}]", m.id) for i, m in enumerate(self.gripper.body_markers)]
        named += [("storage_marker", self.storage_marker.id)]
        for where, mid in named:
            if mid in seen:
                raise ValueError(f"ArUco id {mid} is used twice: by {seen[mid]} and by {where}")
            seen[mid] = where
        return self


def _field_loc(e: dict) -> list:
    """Where an error is; for a placeholder, the field, not the union branch pydantic tried."""
    loc_parts = list(e["loc"])
    if _is_placeholder(e.get("input")):
        while loc_parts and not isinstance(loc_parts[-1], str) or (loc_parts and loc_parts[-1] in ("matrix", "translation")):
            loc_parts.pop()
    return loc_parts


def _format_one(source: str, e: dict) -> str:
    loc_parts = _field_loc(e)
    msg = e["msg"].removeprefix("Value error, ")
    value = e.get("input")
    if _is_placeholder(value):
        msg = f"still a placeholder: {value.removeprefix('PLACEHOLDER').lstrip(': ')}"
    elif e["type"] == "extra_forbidden":
        msg = "unknown key"
    elif e["type"] in ("missing", "too_long") and loc_parts and isinstance(loc_parts[-1], int):
        loc_parts.pop()  # a fixed-length list (a vector, a quaternion) of the wrong length
        msg = "has the wrong number of elements"
    elif e["type"] == "missing":
        msg = "required field is missing"
    loc = ".".join(str(p) if str(p).isprintable() else repr(p) for p in loc_parts) or "(top level)"
    # one line, whatever the keys and values hold
    return " ".join(f"{source}: {loc}: {msg}".split())


def _format_error(source: str, err: ValidationError) -> str:
    more = len(err.errors()) - 1
    return _format_one(source, err.errors()[0]) + (f" (and {more} more problem{'s' * (more > 1)})" if more else "")


def format_errors(source: str, data: object, root: Path | None, model=None) -> list[str]:
    """Every problem of a parsed session.yaml, one line each (``agrumi check``);
    the same line twice (a placeholder tried against each form) only once."""
    if not isinstance(data, dict):
        return [f"{source}: expected a mapping at the top level, got {type(data).__name__}"]
    try:
        (model or SessionConfig).model_validate(data, context={"root": root})
    except ValidationError as e:
        return list(dict.fromkeys(_format_one(source, x) for x in e.errors()))
    return []


def validate_config(data: object, root: Path | None, source: str = "session.yaml") -> SessionConfig:
    """Validate a parsed session.yaml. ``root`` is the session folder the relative
    paths are checked against (None skips the file checks)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return SessionConfig.model_validate(data, context={"root": root})
    except ValidationError as e:
        raise ConfigError(_format_error(source, e)) from None


#: UMI's TCP in the GoPro's camera frame (06_generate_dataset_plan.py: 0.086 m
#: down to the gripper's centre line, 0.01465 m optical centre to mount plus
#: the 0.205 m mount-to-fingertip default)
UMI_TCP_OFFSET_M = (0.0, 0.086, 0.01465 + 0.205)

#: What a stage reads of session.yaml (``load_session(needs=...)``): a
#: placeholder anywhere else does not stop it. Dotted prefixes of the fields.
STAGE_NEEDS = {
    # segment: the on-board video and its intrinsics, the finger and storage markers
    "onboard": ("format_version", "onboard.video", "onboard.intrinsics", "onboard.gripper_calibration", "onboard.mask_polygons",
                "gripper.dictionary", "gripper.left_finger", "gripper.right_finger", "gripper.finger_nominal_depth_m",
                "gripper.finger_depth_tolerance_m", "storage_marker", "thresholds", "segmentation", "output_dir"),
    # markers: only the dictionary; a marker whose id or size is a placeholder is left out
    "markers": ("format_version", "gripper.dictionary"),
}


def _stand_in(loc: list, k: int):
    """A valid value for a placeholder the stage does not read (None: none exists).
    Session.placeholders names each, so nothing mistakes it for the user's."""
    name = loc[-1] if loc else None
    if isinstance(name, str) and name.startswith("T_"):
        return {"matrix": np.eye(4).tolist()}
    if name == "tcp_offset_m":
        return list(UMI_TCP_OFFSET_M)  # UMI's gripper: segment masks the fingers' box around it
    if name == "size_m":
        return 1.0
    if name == "id":
        return 1_000_000 + k  # unique: the id checks must not trip on stand-ins
    return None


def validate_for(data: object, root: Path | None, source: str, needs: str | tuple[str, ...]) -> tuple[SessionConfig, tuple[str, ...]]:
    """Validate for a stage that reads only ``needs`` (a STAGE_NEEDS key or dotted
    prefixes): a placeholder elsewhere gets a stand-in and is returned by name;
    anything else wrong, anywhere, and any placeholder in ``needs`` is a ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    prefixes = STAGE_NEEDS[needs] if isinstance(needs, str) else tuple(needs)
    seg = data.get("segmentation")
    if needs == "onboard" and isinstance(seg, dict) and seg.get("distance_from") == "tcp":
        prefixes += ("gripper.tcp_offset_m",)  # the storage distance is then measured from the TCP
    try:
        return SessionConfig.model_validate(data, context={"root": root}), ()
    except ValidationError as e:
        errors = e.errors()
    dotted = lambda loc: ".".join(map(str, loc))  # noqa: E731
    needed = lambda d: any(d == p or d.startswith(p + ".") for p in prefixes)  # noqa: E731
    blocking = [x for x in errors if not _is_placeholder(x.get("input")) or needed(dotted(_field_loc(x)))]
    if not blocking:
        import copy

        fixed, names = copy.deepcopy(data), []
        for k, x in enumerate(errors):
            loc = _field_loc(x)
            names.append(dotted(loc))
            value = _stand_in(loc, k)
            if value is not None:
                node = fixed
                for key in loc[:-1]:
                    node = node[key]
                node[loc[-1]] = value
        try:
            return SessionConfig.model_validate(fixed, context={"root": root, "placeholders_ok": True}), tuple(dict.fromkeys(names))
        except ValidationError as e2:
            blocking = e2.errors()
    more = len(blocking) - 1
    raise ConfigError(_format_one(source, blocking[0]) + (f" (and {more} more problem{'s' * (more > 1)})" if more else ""))


@dataclass(frozen=True)
class Session:
    """A loaded session: the validated configuration and the folder it lives in."""

    root: Path
    config: SessionConfig
    #: the fields still PLACEHOLDER that the loading stage does not read
    #: (``load_session(needs=...)``), dotted; the config holds stand-ins there
    placeholders: tuple[str, ...] = ()

    def path(self, relative: str) -> Path:
        # normalised: messages name "videos/x.mp4", not "session/../videos/x.mp4"
        return Path(os.path.normpath(self.root / relative))

    @property
    def output(self) -> Path:
        return self.root / self.config.output_dir

    def onboard_camera(self, width: int, height: int):
        """The on-board fisheye at the video's resolution (scaled as UMI does)."""
        from .io import read_openicc_intrinsics

        return read_openicc_intrinsics(self.path(self.config.onboard.intrinsics)).scaled(width, height)

    def external_camera(self, name: str):
        from .io import read_pinhole_intrinsics

        return read_pinhole_intrinsics(self.path(self.config.external_cameras[name].intrinsics))


def load_session(path: str | Path, needs: str | tuple[str, ...] | None = None) -> Session:
    """Load and validate ``SESSION/session.yaml`` (``path`` is the folder or the file),
    including the calibration files it points to. ``needs`` (a STAGE_NEEDS key,
    e.g. "onboard" for segment): only those fields must be filled in; a
    placeholder elsewhere is listed in ``Session.placeholders``."""
    from .io import read_openicc_intrinsics, read_pinhole_intrinsics, read_yaml

    p = Path(path)
    file = p / "session.yaml" if p.is_dir() else p
    if not file.is_file():
        raise ConfigError(f"{file}: no session.yaml found (run 'agrumi simulate' or 'agrumi init' to make one)")
    if needs is None:
        cfg, placeholders = validate_config(read_yaml(file), file.parent, str(file)), ()
    else:
        cfg, placeholders = validate_for(read_yaml(file), file.parent, str(file), needs)
    session = Session(root=file.parent, config=cfg, placeholders=placeholders)
    if not _is_placeholder(cfg.onboard.intrinsics):
        read_openicc_intrinsics(session.path(cfg.onboard.intrinsics))
    for cam in cfg.external_cameras.values():
        if not _is_placeholder(cam.intrinsics):
            read_pinhole_intrinsics(session.path(cam.intrinsics))
    # a stage killed while moving its outputs into place is finished (or its
    # partial outputs removed) before anything reads them: no mix is ever read
    from .io import recover_outputs

    recover_outputs(session.output)
    return session
