"""A user's own recordings in: ``agrumi init`` makes a session folder around
real videos, and ``agrumi check`` reports everything that is missing or
implausible before any stage runs.

``init`` writes a ``session.yaml`` with every value it can know (UMI's marker
ids and sizes from its ``aruco_config.yaml``, the GoPro's intrinsics, its IMU
from the MP4's GPMF track, UMI's GoPro IMU extrinsic, the paper's
thresholds) and a string starting with ``PLACEHOLDER`` wherever only the user
can know the value (the cameras' mounts over their tags, the external
intrinsics, the body markers' poses on the gripper, the TCP). ``check`` lists
each placeholder and every other problem, one line each.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, io
from .config import DEFAULT_TASK, UMI_TCP_OFFSET_M, ImuNoise, format_errors
from .errors import AgrumiError, ConfigError, InputError
from .progress import ProgressFn, no_progress

PLACEHOLDER = "PLACEHOLDER"
#: the paper's thresholds for apples (docs/session-format.md); a user checks them
DEFAULT_THRESHOLDS = {"max_gripper_width_m": 0.086, "max_fruit_size_m": 0.075, "storage_leave_distance_m": 0.60}
#: UMI's aruco_config.yaml: finger ids of gripper 0, the 60 mm ids, the 160 mm table-marker range
UMI_FINGER_IDS = (0, 1)
UMI_STORAGE_IDS = range(12, 20)


def read_umi_aruco_config(path: str | Path) -> tuple[str, dict[int, float], float]:
    """(dictionary name, {id: size m}, default size m) of UMI's aruco_config.yaml."""
    path = Path(path)
    d = io.read_yaml(path)
    try:
        name = d["aruco_dict"]["predefined"]
        sizes = d["marker_size_map"]
    except (KeyError, TypeError):
        raise ConfigError(f"{path}: expected UMI's layout: aruco_dict.predefined and marker_size_map") from None
    default = float(sizes.get("default", 0.16))
    try:
        return str(name), {int(k): float(v) for k, v in sizes.items() if k != "default"}, default
    except (TypeError, ValueError):
        raise ConfigError(f"{path}: marker_size_map: expected id: size in metres") from None


@dataclass(frozen=True)
class UmiMarkers:
    """UMI's marker ids and sizes: its aruco_config.yaml, or UMI's defaults."""

    dictionary: str = "DICT_4X4_50"
    sizes: tuple[tuple[int, float], ...] = ((0, 0.016), (1, 0.016), (2, 0.06), (3, 0.06), (4, 0.06), (5, 0.06), (12, 0.16))
    default_size: float = 0.16

    @classmethod
    def read(cls, path: str | Path | None) -> "UmiMarkers":
        if path is None:
            return cls()
        name, sizes, default = read_umi_aruco_config(path)
        return cls(name, tuple(sorted(sizes.items())), default)

    def size(self, marker_id: int) -> float:
        return dict(self.sizes).get(marker_id, self.default_size)

    def marker(self, marker_id: int) -> dict:
        return {"id": marker_id, "size_m": self.size(marker_id)}

    def storage(self) -> dict:
        """The first of UMI's table-marker ids the config lists (12 if none)."""
        ids = dict(self.sizes)
        return self.marker(next((i for i in UMI_STORAGE_IDS if i in ids), 12))


def _imu_block(path: str, rate_hz: float) -> dict:
    """session.yaml's onboard.imu for a GoPro in UMI's mount."""
    from .imu import UMI_GOPRO_T_IMU_CAM

    return {"source": "json", "path": path, "rate_hz": rate_hz, "T_imu_cam": {"matrix": UMI_GOPRO_T_IMU_CAM.tolist()},
            "time_offset_s": 0.0, "noise": ImuNoise().model_dump()}


def _rel(path: Path, root: Path) -> str:
    """How session.yaml names an input (referenced, never copied): relative to
    the session folder if inside it, else absolute, so the folder can move."""
    a, r = os.path.abspath(path), os.path.abspath(root)
    return os.path.relpath(a, r) if os.path.commonpath([a, r]) == r else a


def _gyro_rate_hz(imu_json: Path) -> float:
    """session.yaml's onboard.imu.rate_hz: the gyroscope's measured rate."""
    return round(float(io.read_imu_json(imu_json).gyro.rate_hz), 3)


def run_init(session_dir: str | Path, onboard: str | Path, externals: dict[str, str | Path], *,
             gripper_calibration: str | Path | None = None, aruco_config: str | Path | None = None,
             intrinsics: str | Path | None = None, progress: ProgressFn = no_progress) -> Path:
    """Make ``session_dir`` with a session.yaml for these videos; returns its path."""
    from .camera import UMI_GOPRO_2_7K
    from .gopro import run_imu

    root = Path(session_dir)
    if (root / "session.yaml").exists():
        raise InputError(f"{root / 'session.yaml'}: exists already; init never overwrites a session (choose another folder)")
    for name, p in [("--onboard", onboard), ("--gripper-calibration", gripper_calibration)] + [
            (f"--external {k}", v) for k, v in externals.items()]:
        if p is not None and not Path(p).is_file():
            raise InputError(f"{name}: file not found: {p}")
    if len(externals) < 2:
        raise InputError(f"--external: {len(externals)} camera(s) given; two or more are needed (each must see another's tag)")
    progress("init", 0, 3)
    root.mkdir(parents=True, exist_ok=True)
    (root / "onboard").mkdir(exist_ok=True)
    (root / "calibration").mkdir(exist_ok=True)
    run_imu(onboard, root / "onboard/imu_data.json")  # an MP4 without GPMF stops here, clearly
    progress("init", 1, 3)
    if intrinsics is not None:
        intr_rel = "calibration/" + Path(intrinsics).name
        io.read_openicc_intrinsics(intrinsics)  # a bad file stops here
        io.write_text(root / intr_rel, Path(intrinsics).read_text())
    else:
        intr_rel = "calibration/gopro_intrinsics_2_7k.json"
        io.write_openicc_intrinsics(root / intr_rel, UMI_GOPRO_2_7K, 59.94005994005994)
    um = UmiMarkers.read(aruco_config)
    mount = f"{PLACEHOLDER}: the tag's pose in this camera's frame, from the mount (docs/real-data.md)"
    cfg = {
        "format_version": 1,
        "name": root.resolve().name,
        "task": DEFAULT_TASK,
        "onboard": {
            "video": _rel(onboard, root),
            "intrinsics": intr_rel,
            **({"gripper_calibration": _rel(gripper_calibration, root)} if gripper_calibration else {}),
            "imu": _imu_block("onboard/imu_data.json", _gyro_rate_hz(root / "onboard/imu_data.json")),
        },
        "gripper": {
            "dictionary": um.dictionary,
            "left_finger": um.marker(UMI_FINGER_IDS[0]),
            "right_finger": um.marker(UMI_FINGER_IDS[1]),
            "body_markers": [{**um.marker(i), "group": "cube",
                              "T_cam_marker": f"{PLACEHOLDER}: marker {i}'s pose in the on-board camera frame (docs/real-data.md)"}
                             for i in (2, 3, 4, 5)],
            "tcp_offset_m": f"{PLACEHOLDER}: the TCP (between the fingertips) in the on-board camera frame, metres",
        },
        "storage_marker": um.storage(),
        "external_cameras": {
            name: {"video": _rel(v, root),
                   "intrinsics": f"{PLACEHOLDER}: run 'agrumi calibrate-camera {v} -o calibration/{name}_intrinsics.json'",
                   "tag": {"id": k, "size_m": f"{PLACEHOLDER}: the tag36h11 black square's edge, metres", "T_tag_cam": mount}}
            for k, (name, v) in enumerate(sorted(externals.items()))
        },
        "thresholds": dict(DEFAULT_THRESHOLDS),
        "output_dir": "output",
    }
    header = (f"# agrumi session, written by agrumi {__version__} init. Fields: docs/session-format.md\n"
              f"# Values starting with {PLACEHOLDER} must be filled in before the stages that read them ('segment' and\n"
              f"# 'markers' need none of these); 'agrumi check {root}' lists them.\n"
              "# thresholds: the paper's, for apples: check them for your fruit and gripper.\n")
    io.write_yaml(root / "session.yaml", cfg, header)
    progress("init", 3, 3)
    return root / "session.yaml"


@dataclass
class CheckReport:
    problems: list[str] = field(default_factory=list)
    info: list[str] = field(default_factory=list)
    #: likely wrong but not certainly: printed, not failing the check
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _aspect_name(w: int, h: int) -> str:
    r = w / h
    for a, b in ((4, 3), (16, 9), (3, 2), (1, 1), (8, 7), (2, 1), (21, 9)):
        if abs(r - a / b) / (a / b) < 0.02:
            return f"{a}:{b}"
    return f"{r:.2f}:1"


def check_intrinsics_resolution(intrinsics_size: tuple[int, int], video_size: tuple[int, int], what: str,
                                scalable: bool = True) -> tuple[str, str]:
    """(level, message) for a calibration of ``intrinsics_size`` used on a video
    of ``video_size``: level "info" (same size, or a scalable calibration of the
    same aspect ratio: UMI scales it), "warning" (scaled across aspect ratios:
    another sensor crop, where the scaled model is likely wrong) or "problem"
    (a calibration that is not scaled, at another size). Aspect ratios within
    2 % count as one (854x480 and 848x480 are both 16:9)."""
    (cw, ch), (vw, vh) = intrinsics_size, video_size
    if (cw, ch) == (vw, vh):
        return "info", f"{what}: calibrated at {cw}x{ch}, the video's size"
    if not scalable:
        return "problem", f"{what}: calibrated at {cw}x{ch} but the video is {vw}x{vh} (calibrate at the recording's resolution)"
    if abs((vw / vh) / (cw / ch) - 1) < 0.02:
        return "info", f"{what}: {cw}x{ch} scaled to {vw}x{vh} as UMI scales it"
    return "warning", (f"{what}: a {_aspect_name(cw, ch)} calibration ({cw}x{ch}) scaled onto a {_aspect_name(vw, vh)} video "
                       f"({vw}x{vh}): another aspect ratio is usually another sensor crop, which UMI's scaling (the full "
                       "height kept, the sides cropped or padded) does not model; calibrate in this video mode, or record "
                       "in the calibration's")


def _video_info(path: Path) -> tuple[str | None, tuple[int, int] | None, float, float]:
    from .video import VideoReader

    try:
        with VideoReader(path) as r:
            n = len(r.index().pts)
            return None, (r.width, r.height), r.fps, n / r.fps if r.fps else float("nan")
    except AgrumiError as e:
        return str(e), None, float("nan"), float("nan")


def run_check(session_path: str | Path, progress: ProgressFn = no_progress) -> CheckReport:
    """Every missing or implausible value of a session, before any stage runs."""
    from .config import SessionConfig, load_session

    p = Path(session_path)
    file = p / "session.yaml" if p.is_dir() else p
    rep = CheckReport()
    if not file.is_file():
        rep.problems.append(f"{file}: no session.yaml (run 'agrumi init' to make one)")
        return rep
    root = file.parent
    data = io.read_yaml(file)
    rep.problems += format_errors(str(file), data, root, SessionConfig)
    progress("check", 1, 4)
    # the videos and the IMU, whatever else is wrong
    onboard = (data.get("onboard") or {}) if isinstance(data, dict) else {}
    videos = [("onboard.video", onboard.get("video")), ("onboard.gripper_calibration", onboard.get("gripper_calibration"))]
    for name, cam in ((data.get("external_cameras") or {}) if isinstance(data, dict) else {}).items():
        videos.append((f"external_cameras.{name}.video", (cam or {}).get("video")))
    sizes, durations = {}, {}
    for key, v in videos:
        if not isinstance(v, str) or not (root / v).is_file():
            continue  # already a problem above (or optional and absent)
        err, wh, fps, dur = _video_info(root / v)
        if err:
            rep.problems.append(f"{file}: {key}: not a readable video ({err})")
            continue
        sizes[key], durations[key] = wh, dur
        rep.info.append(f"{key}: {v}: {wh[0]}x{wh[1]}, {fps:.3f} fps, {dur:.1f} s")
        if not 10 <= fps <= 300:
            rep.problems.append(f"{file}: {key}: {fps:.2f} fps is implausible (expected 10-300)")
    progress("check", 2, 4)
    imu = onboard.get("imu") or {}
    if isinstance(imu.get("path"), str) and (root / imu["path"]).is_file():
        try:
            d = io.read_imu_json(root / imu["path"])
            for name, s in (("accelerometer", d.accel), ("gyroscope", d.gyro)):
                rep.info.append(f"onboard.imu: {name}: {len(s.t_s)} samples, {s.rate_hz:.1f} Hz, {s.t_s[0]:.3f} to {s.t_s[-1]:.3f} s")
                if not 50 <= s.rate_hz <= 2000:
                    rep.problems.append(f"{file}: onboard.imu: the {name} runs at {s.rate_hz:.1f} Hz (expected 50-2000)")
            dur = durations.get("onboard.video")
            if dur:
                cover = (min(d.gyro.t_s[-1], dur) - max(d.gyro.t_s[0], 0.0)) / dur
                if cover < 0.9:
                    rep.problems.append(f"{file}: onboard.imu: covers {cover:.0%} of the on-board video (expected 90 % or more)")
        except AgrumiError as e:
            rep.problems.append(f"{file}: onboard.imu.path: {e}")
    progress("check", 3, 4)
    # calibrations against the videos' resolutions: the on-board one whenever
    # its part of the file is sound (placeholders elsewhere do not hide it)
    wh, sound = sizes.get("onboard.video"), not rep.problems
    try:
        s = load_session(root, needs="onboard") if wh else None
    except ConfigError:
        s = None  # each of its problems is listed above
    except AgrumiError as e:  # the intrinsics file's contents
        s, sound = None, False
        rep.problems.append(f"{file}: onboard.intrinsics: {e}")
    if s is not None:
        cam = s.onboard_camera(*wh)
        src = io.read_openicc_intrinsics(s.path(s.config.onboard.intrinsics))
        level, msg = check_intrinsics_resolution((src.width, src.height), wh, "onboard.intrinsics")
        if level == "info":
            rep.info.append(f"{msg} (focal {src.fx:.1f} -> {cam.fx:.1f} px)")
        else:
            rep.warnings.append(f"{file}: {msg}")
        if not (0 < cam.cx < wh[0] and 0 < cam.cy < wh[1]):
            rep.problems.append(f"{file}: onboard.intrinsics: the principal point ({cam.cx:.0f}, {cam.cy:.0f}) falls "
                                f"outside the {wh[0]}x{wh[1]} video: a calibration of another camera or mode?")
    if sound:
        s = load_session(root)
        c = s.config
        for name, ext in c.external_cameras.items():
            wh = sizes.get(f"external_cameras.{name}.video")
            cam = s.external_camera(name)
            if wh:
                level, msg = check_intrinsics_resolution((cam.width, cam.height), wh, f"external_cameras.{name}.intrinsics",
                                                         scalable=False)
                if level == "problem":
                    rep.problems.append(f"{file}: {msg}")
        if np.linalg.norm(c.gripper.tcp_offset_m) > 0.5:
            rep.problems.append(f"{file}: gripper.tcp_offset_m: {np.linalg.norm(c.gripper.tcp_offset_m):.2f} m from the camera "
                                "is implausible (expected under 0.5 m)")
    progress("check", 4, 4)
    return rep


#: UMI's folder names (00_process_videos.py): the kind, the camera serial from
#: the MP4's QuickTime:CameraSerialNumber, the start time
_UMI_FOLDER = re.compile(r"^(demo|gripper_calibration)_(.+)_(\d{4}\.\d\d\.\d\d_\d\d\.\d\d\.\d\d\.\d+)$")


def umi_camera_serial(folder: Path) -> str | None:
    """The camera serial of a UMI demo or gripper calibration folder: from its
    name, where UMI's 00_process_videos.py writes the MP4's serial, else from the
    MP4's own GPMF (CASN, the value UMI reads with exiftool); None if neither."""
    m = _UMI_FOLDER.match(folder.name)
    if m:
        return m.group(2)
    from .gopro import read_gopro_telemetry

    try:
        return read_gopro_telemetry(folder / "raw_video.mp4").serial
    except AgrumiError:
        return None


def run_init_from_umi(session_dir: str | Path, umi_dir: str | Path, progress: ProgressFn = no_progress,
                      notes: list[str] | None = None) -> list[Path]:
    """One agrumi session per UMI demo (``demos/demo_*/raw_video.mp4``, with its
    ``imu_data.json`` or the IMU extracted from the MP4): the demo's video is the
    on-board video, its camera's gripper calibration clip (matched by camera
    serial, as UMI's 06_generate_dataset_plan.py does) the width's, UMI's
    intrinsics, marker sizes and TCP fill the rest, and no external camera is
    listed (a UMI session has none): ``segment`` and ``evaluate --orbslam`` run
    on it. Returns the session.yaml paths; ``notes`` gets one line per demo
    without a calibration clip of its camera."""
    from .camera import UMI_GOPRO_2_7K

    umi, out = Path(umi_dir), Path(session_dir)
    if not umi.exists():
        raise InputError(f"{umi}: not found")
    if not umi.is_dir():
        raise InputError(f"{umi}: not a folder (expected a UMI session folder with demos/)")
    demos = sorted(d for d in (umi / "demos").glob("demo_*") if (d / "raw_video.mp4").is_file())
    if not demos:
        raise InputError(f"{umi}: no demos/demo_*/raw_video.mp4 (expected UMI's session layout after 00_process_videos.py)")
    if out.exists() and any(out.iterdir()):
        raise InputError(f"{out}: exists and is not empty; init never overwrites (choose another folder)")
    clips = {}  # serial -> the first (earliest) clip of that camera
    for c in sorted((umi / "demos").glob("gripper_calibration_*/raw_video.mp4")):
        clips.setdefault(umi_camera_serial(c.parent), c)
    clips.pop(None, None)  # a clip of no known camera matches no demo
    aruco = umi / "aruco_config.yaml"
    um = UmiMarkers.read(aruco if aruco.is_file() else None)
    written = []
    for k, demo in enumerate(demos):
        progress("init", k, len(demos))
        root = out / demo.name
        (root / "calibration").mkdir(parents=True)
        io.write_openicc_intrinsics(root / "calibration/gopro_intrinsics_2_7k.json", UMI_GOPRO_2_7K, 59.94005994005994)
        imu_json = demo / "imu_data.json"
        if not imu_json.is_file():
            from .gopro import run_imu

            run_imu(demo / "raw_video.mp4", root / "imu_data.json")
            imu_json = root / "imu_data.json"
        serial = umi_camera_serial(demo)
        cal = clips.get(serial)
        header = [f"# agrumi session, written by agrumi {__version__} init --from-umi {umi} ({demo.name}).",
                  "# The storage marker: one of UMI's table markers (ids 12-19); set the one by your storage box."]
        if cal is None:
            seen = ", ".join(sorted(clips)) or "none"
            note = (f"{demo.name}: no gripper calibration clip of camera {serial or '(serial unknown)'} in {umi / 'demos'} "
                    f"(clips of cameras: {seen}); segment calibrates the width from the demo itself")
            header.append(f"# {note}.")
            if notes is not None:
                notes.append(note)
        traj = demo / "camera_trajectory.csv"
        header.append(f"# UMI's ORB-SLAM3 trajectory for 'agrumi evaluate --orbslam': {traj}" if traj.is_file() else
                      f"# No UMI ORB-SLAM3 trajectory (camera_trajectory.csv) in {demo} yet: UMI's 03_batch_slam.py writes it.")
        cfg = {
            "format_version": 1, "name": demo.name, "task": DEFAULT_TASK,
            "onboard": {
                "video": _rel(demo / "raw_video.mp4", root), "intrinsics": "calibration/gopro_intrinsics_2_7k.json",
                **({"gripper_calibration": _rel(cal, root)} if cal else {}),
                "imu": _imu_block(_rel(imu_json, root), _gyro_rate_hz(imu_json)),
            },
            "gripper": {"dictionary": um.dictionary, "left_finger": um.marker(UMI_FINGER_IDS[0]),
                        "right_finger": um.marker(UMI_FINGER_IDS[1]), "tcp_offset_m": list(UMI_TCP_OFFSET_M)},
            "storage_marker": um.storage(),
            "external_cameras": {},
            "thresholds": dict(DEFAULT_THRESHOLDS),
            "output_dir": "output",
        }
        io.write_yaml(root / "session.yaml", cfg, "\n".join(header) + "\n")
        written.append(root / "session.yaml")
    progress("init", len(demos), len(demos))
    return written


def check_stage_videos(session, cameras: list[str] = (), onboard: bool = False) -> list[str]:
    """The stages' own check of each video against its intrinsics (not only
    ``agrumi check``'s): an external calibration at another size is an
    InputError naming the camera, the sizes and the files; an on-board one
    scaled across aspect ratios is returned as a warning."""
    warnings = []
    todo = [(name, session.path(session.config.external_cameras[name].video), False) for name in cameras]
    if onboard:
        todo.append(("onboard", session.path(session.config.onboard.video), True))
    for name, video, scalable in todo:
        err, wh, _, _ = _video_info(video)
        if err is not None:
            raise InputError(err)
        if scalable:
            src = io.read_openicc_intrinsics(session.path(session.config.onboard.intrinsics))
            where = session.path(session.config.onboard.intrinsics)
            level, msg = check_intrinsics_resolution((src.width, src.height), wh, "onboard.intrinsics")
        else:
            cam = session.external_camera(name)
            where = session.path(session.config.external_cameras[name].intrinsics)
            level, msg = check_intrinsics_resolution((cam.width, cam.height), wh, f"external_cameras.{name}.intrinsics",
                                                     scalable=False)
        if level == "problem":
            raise InputError(f"{where}: {msg} ({video} is {wh[0]}x{wh[1]})")
        if level == "warning":
            warnings.append(f"{where}: {msg}")
    return warnings
