"""``segment``: task samples from one continuous on-board video.

Per frame: ArUco detection (sub-pixel corners, the session's mask applied),
each marker's pose from bearing vectors (right over the whole fisheye image,
IPPE with its two solutions compared), UMI's gripper width and the distance to
the storage marker. The signals then go to ``events.detect_tasks``.
Outputs in ``SESSION/output/``, each written atomically: ``segments.json``,
``signals.csv``, ``tag_detection.pkl`` (UMI's format), ``segments.png`` and,
with ``clips``, one MP4 per task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import io
from .camera import canonical_to_pixels
from .config import Session, load_session
from .flow import gripper_box
from .detection import Detections, MarkerJob, detect_markers
from .errors import InputError
from .progress import ProgressFn, no_progress
from .video import VideoReader, VideoWriter


def umi_gripper_width(tag_dict: dict, left_id: int, right_id: int, nominal_z: float = 0.072, z_tolerance: float = 0.008) -> float | None:
    """UMI's ``get_gripper_width``: the x distance between the two finger-marker
    centres in the camera frame, each kept only if its depth is within
    ``nominal_z ± z_tolerance``; with one finger, twice its |x|."""
    xs = {}
    for key, mid in (("left", left_id), ("right", right_id)):
        if mid in tag_dict:
            tvec = tag_dict[mid]["tvec"]
            if nominal_z - z_tolerance < tvec[-1] < nominal_z + z_tolerance:
                xs[key] = tvec[0]
    if "left" in xs and "right" in xs:
        return float(xs["right"] - xs["left"])
    if xs:
        return float(abs(next(iter(xs.values()))) * 2)
    return None


def mask_image(width: int, height: int, polygons: list) -> np.ndarray | None:
    """uint8 mask (255 = ignore) of the session's canonical-coordinate polygons."""
    if not polygons:
        return None
    m = np.zeros((height, width), np.uint8)
    for poly in polygons:
        cv2.fillPoly(m, [np.round(canonical_to_pixels(poly, width, height)).astype(np.int32)], 255)
    return m


def onboard_job(session: Session, video: Path, ids: dict[int, float], fast: bool = True, rotation: bool = False) -> MarkerJob:
    """The detection job for an on-board video: the markers ``ids`` ({id:
    size}) and their poses; see ``detect_video``."""
    with VideoReader(video) as r:
        cam = session.onboard_camera(r.width, r.height)
        mask = mask_image(r.width, r.height, session.config.onboard.mask_polygons)
    th = session.config.thresholds
    box = gripper_box(np.asarray(session.config.gripper.tcp_offset_m), th.max_gripper_width_m, th.max_fruit_size_m)
    return MarkerJob(Path(video), session.config.gripper.dictionary, frozenset(ids), cam, dict(ids), mask, {} if fast else None,
                     rotation=rotation, fixed_box=box)


def detect_video(session: Session, video: Path, ids: dict[int, float], label: str, progress: ProgressFn,
                 fast: bool = True, workers: int | None = None, rotation: bool = False) -> Detections:
    """UMI's tag_dict for every frame of an on-board video: the markers ``ids``
    ({id: size}) and their poses. ``fast`` tracks them (``markers.TrackingDetector``);
    ``fast=False`` searches every whole frame at full resolution, as UMI does.
    ``rotation``: the camera's frame-to-frame rotation too (``flow``), which
    times the IMU against the video (``clocksync``)."""
    return detect_markers([onboard_job(session, video, ids, fast, rotation)], label, progress, workers)[0]


def raw_widths(d: Detections, session: Session) -> np.ndarray:
    g = session.config.gripper
    w = [umi_gripper_width(t, g.left_finger.id, g.right_finger.id, g.finger_nominal_depth_m, g.finger_depth_tolerance_m) for t in d.tag_dicts]
    return np.array([np.nan if x is None else x for x in w])


@dataclass(frozen=True)
class WidthCalibration:
    """calibrated = raw - offset (UMI's: measured [min, max] -> actual [0, max - min])."""

    offset_m: float
    source: str  # "calibration clip" or "demo"
    raw_min_m: float
    raw_max_m: float


def calibrate_from_clip(raw: np.ndarray) -> WidthCalibration:
    """UMI's calibrate_gripper_range: the clip's smallest raw width is closed (0)."""
    ok = raw[np.isfinite(raw)]
    if len(ok) < 10:
        raise InputError(f"gripper calibration clip: finger markers measured in only {len(ok)} frames")
    return WidthCalibration(float(ok.min()), "calibration clip", float(ok.min()), float(ok.max()))


def calibrate_from_demo(raw: np.ndarray, max_gripper_width_m: float) -> WidthCalibration:
    """Without a clip, the demo never closes the gripper fully, but it is open most
    of the time: the median of the upper cluster of raw widths is the fully open
    jaw, whose true gap is the session's ``max_gripper_width_m``."""
    ok = raw[np.isfinite(raw)]
    if len(ok) < 10:
        raise InputError(f"finger markers measured in only {len(ok)} frames: cannot calibrate the width")
    lo, hi = np.percentile(ok, [2, 98])
    open_raw = float(np.median(ok[ok > (lo + hi) / 2]))
    return WidthCalibration(open_raw - max_gripper_width_m, "demo", float(ok.min()), float(ok.max()))


@dataclass
class SegmentResult:
    tasks: list  # of events.TaskSpan
    thresholds: dict
    calibration: WidthCalibration
    detection_rates: dict[str, float]
    outputs: list[Path] = field(default_factory=list)
    suggestions: tuple[dict, list[str]] | None = None
    warnings: list[str] = field(default_factory=list)  # e.g. intrinsics scaled across aspect ratios


def _longest_gap_s(found: np.ndarray, fps: float) -> float:
    best = run = 0
    for f in found:
        run = 0 if f else run + 1
        best = max(best, run)
    return best / fps


def run_segment(session_path: str | Path, clips: bool = False, suggest: bool = False, progress: ProgressFn = no_progress) -> SegmentResult:
    """Segment the session's on-board video into task samples and write the outputs."""
    session = load_session(session_path, needs="onboard")  # placeholders of the cameras, body markers, TCP: not read here
    from .realdata import check_stage_videos

    warnings = check_stage_videos(session, onboard=True)
    out = session.output
    # outputs are staged and moved into place together; the output folder is
    # checked writable here, before the detection's long work
    with io.staged_outputs(out, "segment", owned=OUTPUTS + ("clips",)) as stage:
        cfg = session.config
        g = cfg.gripper
        ids = {g.left_finger.id: g.left_finger.size_m, g.right_finger.id: g.right_finger.size_m, cfg.storage_marker.id: cfg.storage_marker.size_m}
        jobs = [onboard_job(session, session.path(cfg.onboard.video), ids, rotation=True)]
        if cfg.onboard.gripper_calibration:
            jobs.append(onboard_job(session, session.path(cfg.onboard.gripper_calibration), ids))
        # the calibration clip in the same pool as the demo: its one range runs
        # beside the demo's, not after them (on the paper preset it took 3 s alone)
        _import_in_background("agrumi.plots", "agrumi.events")
        d, *cal = detect_markers(jobs, "segment: detect", progress)
        found = {name: np.array([mid in t for t in d.tag_dicts]) for name, mid in
                 (("left_finger", g.left_finger.id), ("right_finger", g.right_finger.id), ("storage", cfg.storage_marker.id))}
        if not (found["left_finger"].any() or found["right_finger"].any()):
            raise InputError(
                f"{session.path(cfg.onboard.video)}: no finger marker (ids {g.left_finger.id} and {g.right_finger.id}, "
                f"{g.dictionary}) found in any of the {len(d.tag_dicts)} frames checked (100 %)"
            )
        raw = raw_widths(d, session)
        if cal:
            calibration = calibrate_from_clip(raw_widths(cal[0], session))
        else:
            calibration = calibrate_from_demo(raw, cfg.thresholds.max_gripper_width_m)
        width = raw - calibration.offset_m
        tcp = np.asarray(g.tcp_offset_m) if cfg.segmentation.distance_from == "tcp" else np.zeros(3)
        dist = np.array([np.linalg.norm(t[cfg.storage_marker.id]["tvec"] - tcp) if cfg.storage_marker.id in t else np.nan for t in d.tag_dicts])
        from .events import EventParams, detect_tasks, suggest_thresholds

        th, sg = cfg.thresholds, cfg.segmentation
        params = EventParams(th.max_gripper_width_m, th.max_fruit_size_m, th.storage_leave_distance_m,
                             release_fraction=sg.release_fraction, min_state_s=sg.min_state_s, max_gap_s=sg.max_gap_s)
        tasks = detect_tasks(d.times, width, dist, params)
        result = SegmentResult(tasks, {"max_gripper_width_m": th.max_gripper_width_m, "max_fruit_size_m": th.max_fruit_size_m,
                                       "storage_leave_distance_m": th.storage_leave_distance_m, "release_fraction": sg.release_fraction,
                                       "min_state_s": sg.min_state_s, "max_gap_s": sg.max_gap_s, "distance_from": sg.distance_from},
                               calibration, {k: float(v.mean()) for k, v in found.items()})
        result.warnings = warnings
        if suggest:
            result.suggestions = suggest_thresholds(width, dist)
        written = _write_outputs(stage, session, d, raw, width, dist, found, result)
        if clips:
            written += _write_clips(stage, session, d, tasks, progress)
    result.outputs += io.final_paths(stage, out, written)
    return result


def _import_in_background(*modules: str) -> None:
    """Import what the outputs need (matplotlib: ~1 s) while the detection's
    workers run, instead of after them, when it would be the only thing
    running. The parent only waits meanwhile; an import the main thread
    reaches first just waits for this one (Python's import lock)."""
    import importlib
    import threading

    def run() -> None:
        try:
            for m in modules:
                importlib.import_module(m)
        except Exception:  # noqa: BLE001 - the main thread imports it again and reports
            pass

    threading.Thread(target=run, daemon=True).start()


#: the files every run writes (clips/ with --clips)
OUTPUTS = ("segments.json", "signals.csv", "tag_detection.pkl", "segments.png", "onboard_rotation.csv")
#: output/onboard_rotation.csv: the rotation from the previous frame (rad, camera frame)
ONBOARD_ROTATION_COLUMNS = ("frame", "t", "rx", "ry", "rz", "n_tracks")


def _task_json(t, found: dict[str, np.ndarray], fps: float) -> dict:
    sl = slice(t.start_frame, t.end_frame + 1)
    return {
        "index": t.index, "start_time": t.start_time, "end_time": t.end_time, "start_frame": t.start_frame, "end_frame": t.end_frame,
        "grasp_time": t.grasp_time, "release_time": t.release_time, "grasp_frame": t.grasp_frame, "release_frame": t.release_frame,
        "complete": t.complete, "end_inferred": t.end_inferred,
        "quality": {
            **{f"{k}_detection_rate": float(v[sl].mean()) for k, v in found.items()},
            **{f"{k}_longest_gap_s": _longest_gap_s(v[sl], fps) for k, v in found.items() if k != "storage"},
        },
    }


def _write_outputs(out: Path, session: Session, d: Detections, raw, width, dist, found, result: SegmentResult) -> list[Path]:
    from . import __version__

    paths = [out / name for name in OUTPUTS]
    io.write_json(paths[0], {
        "agrumi_version": __version__,
        "video": session.config.onboard.video,
        "fps": d.fps,
        "tasks": [_task_json(t, found, d.fps) for t in result.tasks],
        "thresholds": result.thresholds,
        "width_calibration": result.calibration.__dict__,
        "detection_rates": result.detection_rates,
    })
    rows = np.column_stack([np.arange(len(d.times)), d.times, raw, width, dist, found["left_finger"], found["right_finger"], found["storage"]])
    io.write_csv(paths[1], ["frame", "t", "width_raw_m", "width_m", "storage_distance_m", "left_finger", "right_finger", "storage"], rows)
    io.write_tag_detection_pkl(paths[2], [{"frame_idx": i, "time": t, "tag_dict": td} for i, (t, td) in enumerate(zip(d.times, d.tag_dicts))])
    from .plots import plot_segments

    plot_segments(paths[3], d.times, width, dist, result.tasks, result.thresholds)
    io.write_csv(paths[4], list(ONBOARD_ROTATION_COLUMNS), np.column_stack([np.arange(len(d.times)), d.times, d.rotations]))
    return paths


def _write_clips(out: Path, session: Session, d: Detections, tasks: list, progress: ProgressFn) -> list[Path]:
    paths = []
    with VideoReader(session.path(session.config.onboard.video)) as r:
        writer, k = None, 0
        for i, frame in enumerate(r.frames()):
            while k < len(tasks) and i > tasks[k].end_frame:
                writer.close()
                writer, k = None, k + 1
            if k >= len(tasks):
                break
            if i >= tasks[k].start_frame:
                if writer is None:
                    paths.append(out / "clips" / f"task_{k:03d}.mp4")
                    writer = VideoWriter(paths[-1], r.width, r.height, r.fps)
                writer.write(frame)
            progress("segment: clips", i + 1, len(d.times))
        if writer is not None:
            writer.close()
    return paths
