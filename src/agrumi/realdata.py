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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__, io
from .config import DEFAULT_TASK, ImuNoise, format_errors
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
    """A path relative to the session folder (videos are referenced, never copied)."""
    return os.path.relpath(Path(path).resolve(), root.resolve())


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
    g = run_imu(onboard, root / "onboard/imu_data.json")  # an MP4 without GPMF stops here, clearly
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
            "imu": _imu_block("onboard/imu_data.json", round(float(g.rates_hz["GYRO"]), 3)),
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
              f"# Values starting with {PLACEHOLDER} must be filled in; 'agrumi check {root}' lists them.\n"
              "# thresholds: the paper's, for apples: check them for your fruit and gripper.\n")
    io.write_yaml(root / "session.yaml", cfg, header)
    progress("init", 3, 3)
    return root / "session.yaml"


@dataclass
class CheckReport:
    problems: list[str] = field(default_factory=list)
    info: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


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
    # calibrations against the videos' resolutions
    if not rep.problems:
        s = load_session(root)
        c = s.config
        wh = sizes.get("onboard.video")
        if wh:
            cam = s.onboard_camera(*wh)
            src = io.read_openicc_intrinsics(s.path(c.onboard.intrinsics))
            rep.info.append(f"onboard.intrinsics: {src.width}x{src.height} scaled to {wh[0]}x{wh[1]} as UMI scales it "
                            f"(focal {src.fx:.1f} -> {cam.fx:.1f} px)")
            if not (0 < cam.cx < wh[0] and 0 < cam.cy < wh[1]):
                rep.problems.append(f"{file}: onboard.intrinsics: the principal point ({cam.cx:.0f}, {cam.cy:.0f}) falls "
                                    f"outside the {wh[0]}x{wh[1]} video: a calibration of another camera or mode?")
        for name, ext in c.external_cameras.items():
            wh = sizes.get(f"external_cameras.{name}.video")
            cam = s.external_camera(name)
            if wh and (cam.width, cam.height) != wh:
                rep.problems.append(f"{file}: external_cameras.{name}.intrinsics: calibrated at {cam.width}x{cam.height} "
                                    f"but the video is {wh[0]}x{wh[1]} (calibrate at the recording's resolution)")
        if np.linalg.norm(c.gripper.tcp_offset_m) > 0.5:
            rep.problems.append(f"{file}: gripper.tcp_offset_m: {np.linalg.norm(c.gripper.tcp_offset_m):.2f} m from the camera "
                                "is implausible (expected under 0.5 m)")
    progress("check", 4, 4)
    return rep


#: UMI's TCP in the GoPro's camera frame (06_generate_dataset_plan.py: 0.086 m
#: down to the gripper's centre line, 0.01465 m optical centre to mount plus
#: the 0.205 m mount-to-fingertip default)
UMI_TCP_OFFSET_M = (0.0, 0.086, 0.01465 + 0.205)


def run_init_from_umi(session_dir: str | Path, umi_dir: str | Path, progress: ProgressFn = no_progress) -> list[Path]:
    """One agrumi session per UMI demo (``demos/demo_*/raw_video.mp4`` with its
    ``imu_data.json``): the demo's video is the on-board video, UMI's
    intrinsics, marker sizes and TCP fill the rest, and no external camera is
    listed (a UMI session has none): ``segment`` and ``evaluate --orbslam
    demos/.../camera_trajectory.csv`` run on it. Returns the session.yaml paths."""
    from .camera import UMI_GOPRO_2_7K

    umi, out = Path(umi_dir), Path(session_dir)
    demos = sorted(d for d in (umi / "demos").glob("demo_*") if (d / "raw_video.mp4").is_file())
    if not demos:
        raise InputError(f"{umi}: no demos/demo_*/raw_video.mp4 (expected UMI's session layout after 00_process_videos.py)")
    if out.exists() and any(out.iterdir()):
        raise InputError(f"{out}: exists and is not empty; init never overwrites (choose another folder)")
    cal = sorted((umi / "demos").glob("gripper_calibration_*/raw_video.mp4"))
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
        cfg = {
            "format_version": 1, "name": demo.name, "task": DEFAULT_TASK,
            "onboard": {
                "video": _rel(demo / "raw_video.mp4", root), "intrinsics": "calibration/gopro_intrinsics_2_7k.json",
                **({"gripper_calibration": _rel(cal[0], root)} if cal else {}),
                "imu": _imu_block(_rel(imu_json, root), 200.0),
            },
            "gripper": {"dictionary": um.dictionary, "left_finger": um.marker(UMI_FINGER_IDS[0]),
                        "right_finger": um.marker(UMI_FINGER_IDS[1]), "tcp_offset_m": list(UMI_TCP_OFFSET_M)},
            "storage_marker": um.storage(),
            "external_cameras": {},
            "thresholds": dict(DEFAULT_THRESHOLDS),
            "output_dir": "output",
        }
        header = (f"# agrumi session, written by agrumi {__version__} init --from-umi {umi} ({demo.name}).\n"
                  "# The storage marker: one of UMI's table markers (ids 12-19); set the one by your storage box.\n"
                  f"# UMI's ORB-SLAM3 trajectory for 'agrumi evaluate --orbslam': {demo / 'camera_trajectory.csv'}\n")
        io.write_yaml(root / "session.yaml", cfg, header)
        written.append(root / "session.yaml")
    progress("init", len(demos), len(demos))
    return written
