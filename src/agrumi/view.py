"""``agrumi view``: a Rerun recording (``.rrd``) of a session, at any stage.

It reads only what the stages wrote (``output/``), the session's ground truth
and the videos, and logs whatever of it exists; entity paths, timelines and
the frame conventions are in docs/viewing.md. Videos are decoded frame by
frame and each kept frame is logged as a JPEG at once, so memory stays
bounded whatever the session's length; the per-frame tables (signals,
trajectories) go in one ``send_columns`` call each. The external cameras'
body-marker and tag detections are not on disk (``localize`` keeps them in
memory), so they are detected here, with the library's own detectors, on the
frames that are logged.

``rerun-sdk`` is an optional extra (``agrumi[view]``), imported only inside
``write_recording``. ``check_recording`` reads an ``.rrd`` back with Rerun's
own reader and lists where it disagrees with the session's files.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import io
from .errors import InputError
from .geometry import invert, level_rotation
from .progress import ProgressFn, no_progress

#: defaults of ``agrumi view``: every 2nd frame of each video, longest side 640 px
DEFAULT_EVERY = 2
DEFAULT_MAX_RES = 640
JPEG_QUALITY = 80
#: one uncertainty ellipsoid every this many on-board frames (they are drawn at
#: 3 sigma: at 1 sigma a 2 mm sphere is invisible beside the camera's frustum)
ELLIPSOID_EVERY = 10
ELLIPSOID_SIGMAS = 3.0
#: a stretch longer than this since the last accepted marker pose is a gap
#: (verdict.py's coverage counts frames within 0.2 s of a pose)
GAP_S = 0.2
SESSION_TIME, ONBOARD_FRAME = "session_time", "onboard_frame"
#: colours of the cameras' marker poses (RGB), in the rig's camera order
CAMERA_COLOURS = ((230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240))
#: OpenCV puts pixel centres at integers, Rerun draws pixel i over [i, i + 1]:
#: OpenCV's (u, v) is Rerun's (u + 0.5, v + 0.5). pupil-apriltags' corners are
#: already there (rig.APRILTAG_PIXEL_OFFSET)
OPENCV_TO_RERUN_PX = 0.5
#: pupil-apriltags' quad_decimate for the tags drawn on the external frames
TAG_DECIMATE = 2.0
PHASES = ("approach", "holding", "leaving")  # start -> grasp -> release -> end
SLAM_DIRS = ("slam-mono-inertial", "slam-mono")


@dataclass
class ViewResult:
    """What ``write_recording`` wrote: the file, the rows logged per entity, notes
    (what is missing and why), the wall time."""

    path: Path
    rows: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0


# -- pure math ---------------------------------------------------------------------------
def decimated(n_frames: int, every: int) -> np.ndarray:
    """The frame indices logged of a video of ``n_frames``: 0, every, 2 every, ..."""
    return np.arange(0, n_frames, every)


def image_scale(width: int, height: int, max_res: int | None) -> float:
    """The factor (<= 1) that brings the longest side to ``max_res`` px."""
    return 1.0 if not max_res else min(1.0, max_res / max(width, height))


def boxes_from_corners(corners: list[np.ndarray]) -> np.ndarray:
    """(N,4) axis-aligned boxes [x_min, y_min, x_max, y_max] around (4,2) corners."""
    if not corners:
        return np.zeros((0, 4))
    c = np.asarray(corners, float)
    return np.concatenate([c.min(axis=1), c.max(axis=1)], axis=1)


def phase_per_frame(n_frames: int, tasks: list[dict]) -> np.ndarray:
    """Per on-board frame, the index in PHASES of the task state it is in
    (approach before the grasp, holding until the release, leaving until the
    end); NaN outside every task."""
    out = np.full(n_frames, np.nan)
    for t in tasks:
        a, e = t["start_frame"], t["end_frame"]
        g = t["grasp_frame"] if t.get("grasp_frame") is not None else e
        r = t["release_frame"] if t.get("release_frame") is not None else e
        out[a:g], out[g:r], out[r:e] = 0, 1, 2
    return out


def gap_spans(t_s: np.ndarray, since_update_s: np.ndarray, max_s: float = GAP_S) -> list[tuple[float, float]]:
    """[(start, end)] session-time spans in which the trajectory is more than
    ``max_s`` from its last accepted marker pose."""
    gap = np.r_[False, since_update_s > max_s, False]
    d = np.diff(gap.astype(int))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    last = len(t_s) - 1
    return [(float(t_s[a]), float(t_s[min(b, last)])) for a, b in zip(starts, ends)]


# -- reading what exists -------------------------------------------------------------------
class _Found:
    """Output files read if present; an unreadable one is a note, not an error."""

    def __init__(self, notes: list[str]):
        self.notes = notes

    def get(self, path: Path, reader, what: str, missing_note: bool = True):
        data, error = io.read_if_present(path, reader)
        if error is not None:
            self.notes.append(f"{what} not shown: {error}")
        elif data is None and missing_note:
            self.notes.append(f"no {what} ({path.name} not found)")
        return data


def camera_offsets(time_offsets: dict | None, rig_offsets: dict[str, float | None]) -> dict[str, float]:
    """{camera: clock offset (s)}, session time = camera time + offset: track's
    estimate (``time_offsets.json``'s contents), else rig.json's; a camera with
    neither is left out."""
    out = {k: v for k, v in rig_offsets.items() if v is not None}
    cams = (time_offsets or {}).get("cameras") if isinstance(time_offsets, dict) else None
    for name, c in (cams or {}).items():
        if isinstance(c, dict) and c.get("clock_offset_s") is not None:
            out[name] = float(c["clock_offset_s"])
    return out


def rig_path(output: Path) -> Path:
    """The rig the trajectory was made with: track's re-posed one if it wrote it."""
    return output / "rig_refined.json" if (output / "rig_refined.json").is_file() else output / "rig.json"


# -- writing ---------------------------------------------------------------------------------
def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise InputError("agrumi view needs the Rerun SDK: pip install 'agrumi[view]'") from None
    return rr


def write_recording(session_path: str | Path, out: str | Path | None = None, every: int = DEFAULT_EVERY,
                    max_res: int | None = DEFAULT_MAX_RES, spawn: bool = False, progress: ProgressFn = no_progress) -> ViewResult:
    """Write the session's recording to ``out`` (default ``output/session.rrd``),
    keeping every ``every``-th frame of each video, its longest side at most
    ``max_res`` px (None: full size). With ``spawn``, open it in the Rerun
    viewer afterwards. The file appears only complete (a temporary file beside
    it is renamed)."""
    from .config import load_session

    rr = _rerun()
    if every < 1:
        raise InputError(f"--every: {every} is not 1 or more")
    t0 = time.monotonic()
    session = load_session(session_path)
    path = Path(out) if out is not None else session.output / "session.rrd"
    io.make_dirs(path.parent)
    io.check_can_write(path)
    res = ViewResult(path)
    with io.atomic_path(path) as tmp:
        rec = rr.RecordingStream("agrumi", recording_id=f"{session.config.name}")
        rec.set_log_time_enabled(False)  # only the session's own clocks
        rec.set_log_tick_enabled(False)
        rec.save(str(tmp), default_blueprint=_blueprint(list(session.config.external_cameras)))
        try:
            _Writer(rr, rec, session, every, max_res, res, progress).run()
        finally:
            rec.flush()
            rec.disconnect()
    res.seconds = time.monotonic() - t0
    if spawn:
        _spawn_viewer(path, res)
    return res


def _blueprint(cameras: list[str]):
    """The layout the viewer opens with: the videos and the 3D world above, the
    signals with their thresholds and the task spans below."""
    import rerun.blueprint as rrb

    videos = rrb.Tabs(rrb.Spatial2DView(origin="onboard/image", name="on-board"),
                      *(rrb.Spatial2DView(origin=f"world/rig/cameras/{c}/image", name=c) for c in cameras))
    width = rrb.TimeSeriesView(name="gripper width (m)", contents=[
        "signals/width_m", "signals/width_raw_m", "signals/thresholds/max_gripper_width_m",
        "signals/thresholds/max_fruit_size_m", "signals/thresholds/release_width_m"])
    distance = rrb.TimeSeriesView(name="storage distance (m)", contents=[
        "signals/storage_distance_m", "signals/thresholds/storage_leave_distance_m"])
    other = rrb.Tabs(rrb.TimeSeriesView(name="task state", contents=["signals/phase"]),
                     rrb.TimeSeriesView(name="position std (m)", contents=["signals/pos_std_m"]))
    spans = rrb.StateTimelineView(name="tasks", origin="tasks")
    return rrb.Blueprint(rrb.Vertical(rrb.Horizontal(videos, rrb.Spatial3DView(origin="world", name="world")),
                                      rrb.Horizontal(rrb.Vertical(width, distance), rrb.Vertical(spans, other)),
                                      row_shares=[3, 2]),
                         collapse_panels=True)


def _spawn_viewer(path: Path, res: ViewResult) -> None:
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        res.notes.append(f"no display here: open {path} with 'rerun {path}' where one runs")
        return
    exe = shutil.which("rerun")
    cmd = [exe, str(path)] if exe else [sys.executable, "-m", "rerun", str(path)]
    subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


class _Writer:
    """Logs one session into an open RecordingStream."""

    def __init__(self, rr, rec, session, every: int, max_res: int | None, res: ViewResult, progress: ProgressFn):
        self.rr, self.rec, self.session = rr, rec, session
        self.every, self.max_res, self.res, self.progress = every, max_res, res, progress
        self.out = session.output
        self.found = _Found(res.notes)

    def columns(self, entity: str, t_s: np.ndarray, columns, frames: tuple[str, np.ndarray] | None = None,
                count: bool = True) -> None:
        rr = self.rr
        idx = [rr.TimeColumn(SESSION_TIME, duration=np.asarray(t_s, float))]
        if frames is not None:
            idx.append(rr.TimeColumn(frames[0], sequence=np.asarray(frames[1], np.int64)))
        self.rec.send_columns(entity, indexes=idx, columns=columns)
        self.res.rows[entity] = self.res.rows.get(entity, 0) + (len(t_s) if count else 0)

    def static(self, entity: str, *archetypes) -> None:
        self.rec.log(entity, *archetypes, static=True)
        self.res.rows.setdefault(entity, 0)

    def run(self) -> None:
        rr, cfg = self.rr, self.session.config
        self.static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        # time_offsets.json once: the gravity levels the view, the clock offsets place the cameras' frames
        offsets_file = self.found.get(self.out / "time_offsets.json", io.read_json, "clock offsets", missing_note=False)
        g = offsets_file.get("gravity_world_m_s2") if isinstance(offsets_file, dict) else None
        if g is None:
            self.res.notes.append("no gravity estimate (time_offsets.json, agrumi track): world/rig is not levelled")
        self.static("world/rig", rr.Transform3D(mat3x3=np.eye(3) if g is None else level_rotation(np.asarray(g, float))))
        segments = self.found.get(self.out / "segments.json", io.read_segments, "task spans")
        self._signals(segments)
        self._tasks(segments)
        rig = self.found.get(rig_path(self.out), io.read_rig_json, "camera poses")
        offsets = camera_offsets(offsets_file, {k: v[1] for k, v in (rig or {}).items()})
        for name in cfg.external_cameras:
            if name not in offsets:
                self.res.notes.append(f"{name}: no clock offset (agrumi track): its frames are on {name}_frame only")
        self._trajectories()
        self._marker_poses(offsets)
        self._rig(rig)
        self._onboard_video()
        for name in cfg.external_cameras:
            self._external_video(name, rig, offsets.get(name))

    # -- on-board -------------------------------------------------------------------------
    def _signals(self, segments: dict | None) -> None:
        rr = self.rr
        sig = self.found.get(self.out / "signals.csv", lambda p: io.read_csv(p, ["frame", "t", "width_m", "storage_distance_m"]),
                             "gripper width and storage distance")
        if sig is None:
            return
        t, frames = sig["t"], sig["frame"].astype(np.int64)
        f = (ONBOARD_FRAME, frames)
        for name in ("width_m", "width_raw_m", "storage_distance_m"):
            if name in sig:
                self.columns(f"signals/{name}", t, rr.Scalars.columns(scalars=sig[name]), f)
        th = (segments or {}).get("thresholds") or {}
        lines = {k: th[k] for k in ("max_gripper_width_m", "max_fruit_size_m", "storage_leave_distance_m") if k in th}
        if "release_fraction" in th and {"max_gripper_width_m", "max_fruit_size_m"} <= lines.keys():
            # events.EventParams.release_width_m: the width that confirms a release
            lines["release_width_m"] = th["max_fruit_size_m"] + th["release_fraction"] * (th["max_gripper_width_m"] - th["max_fruit_size_m"])
        for name, v in lines.items():
            self.columns(f"signals/thresholds/{name}", t, rr.Scalars.columns(scalars=np.full(len(t), float(v))), f)
        if segments is not None:
            self.columns("signals/phase", t, rr.Scalars.columns(scalars=phase_per_frame(len(t), segments["tasks"])), f)

    def _tasks(self, segments: dict | None) -> None:
        rr = self.rr
        if segments is None or not segments["tasks"]:
            return
        ver = self.found.get(self.out / "verdicts.json", io.read_json, "task verdicts") or {}
        verdict = {v.get("index"): v.get("verdict") for v in ver.get("tasks", []) if isinstance(v, dict)}
        tasks = segments["tasks"]
        t = [x["start_time"] for x in tasks]
        labels = [f"task {x['index']}" + (f": {verdict[x['index']]}" if x["index"] in verdict else "")
                  + ("" if x["complete"] else " (incomplete)") for x in tasks]
        self.columns("tasks", np.r_[t, tasks[-1]["end_time"]], rr.StateChange.columns(state=labels + [""]))
        pt, pl = [], []
        for x in tasks:
            for name, key in zip(PHASES, ("start_time", "grasp_time", "release_time")):
                if x.get(key) is not None:
                    pt.append(x[key])
                    pl.append(name)
        self.columns("tasks/phase", np.r_[pt, tasks[-1]["end_time"]], rr.StateChange.columns(state=pl + [""]))

    def _onboard_video(self) -> None:
        cfg = self.session.config
        tags = self.found.get(self.out / "tag_detection.pkl", io.read_tag_detection_pkl, "on-board marker detections")
        names = {cfg.gripper.left_finger.id: "left finger", cfg.gripper.right_finger.id: "right finger",
                 cfg.storage_marker.id: "storage"}

        def detections(i: int) -> dict[int, np.ndarray]:
            if tags is None or i >= len(tags):
                return {}
            return {int(k): np.asarray(v["corners"]) for k, v in tags[i]["tag_dict"].items() if int(k) in names}

        self._video(self.session.path(cfg.onboard.video), "onboard/image", ONBOARD_FRAME, 0.0, "onboard video",
                    boxes=(detections, names) if tags is not None else None)

    # -- external cameras ---------------------------------------------------------------
    def _external_video(self, name: str, rig: dict | None, offset: float | None) -> None:
        from .markers import aruco_detector, apriltag_detector, detect_aruco

        cfg = self.session.config
        cam = cfg.external_cameras[name]
        body = {m.id for m in cfg.gripper.body_markers}
        aruco = aruco_detector(cfg.gripper.dictionary)
        tag_ids = {c.tag.id for c in cfg.external_cameras.values()}
        # the tags are only drawn: on the half-size image the detector is 4
        # times faster and found the same tags (the quick session's cam0)
        tag_finder = apriltag_detector(quad_decimate=TAG_DECIMATE, refine_edges=True)

        def detect(gray: np.ndarray) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
            markers = {i: c for i, c in detect_aruco(aruco, gray).items() if i in body}
            tags = {int(d.tag_id): np.asarray(d.corners) for d in tag_finder.detect(gray) if int(d.tag_id) in tag_ids}
            return markers, tags

        entity = f"world/rig/cameras/{name}/image"
        self._video(self.session.path(cam.video), entity, f"{name}_frame", offset, f"{name} video", detect=detect,
                    pinhole=self.session.external_camera(name) if rig is not None and name in rig else None)

    def _video(self, video: Path, entity: str, timeline: str, offset: float | None, label: str, boxes=None, detect=None,
               pinhole=None) -> None:
        """Log every ``every``-th frame of ``video`` as a JPEG on ``timeline`` (its
        frame index) and, with a known clock ``offset``, on the session clock;
        ``boxes`` (the on-board detections by frame) or ``detect`` (run on the
        logged frame) draw the markers over it."""
        import cv2

        from .video import VideoReader

        rr = self.rr
        with VideoReader(video) as r:
            n = r.n_frames or 0
            s = image_scale(r.width, r.height, self.max_res)
            w, h = max(1, round(r.width * s)), max(1, round(r.height * s))
            if pinhole is not None:
                c = OPENCV_TO_RERUN_PX
                K = np.array([[pinhole.fx * s, 0, (pinhole.cx + c) * s], [0, pinhole.fy * s, (pinhole.cy + c) * s], [0, 0, 1]])
                # the logged image's intrinsics; the distortion is not drawn
                self.static(entity, rr.Pinhole(image_from_camera=K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF,
                                               image_plane_distance=0.3))
            self.res.rows.setdefault(entity, 0)
            for i, rgb in enumerate(r.frames()):
                if i % self.every:
                    continue
                self.rec.set_time(timeline, sequence=i)
                if offset is not None:
                    self.rec.set_time(SESSION_TIME, duration=i / r.fps + offset)
                small = rgb if s == 1.0 else cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
                ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                self.rec.log(entity, rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"))
                self.res.rows[entity] += 1
                if boxes is not None:
                    found, names = boxes
                    d = found(i)
                    self._log_boxes(f"{entity}/markers", [(d[k] + OPENCV_TO_RERUN_PX) * s for k in d], [f"{names[k]} {k}" for k in d],
                                    list(d))
                if detect is not None:
                    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
                    markers, tags = detect(gray)
                    self._log_boxes(f"{entity}/body_markers", [(markers[k] + OPENCV_TO_RERUN_PX) * s for k in markers],
                                    [f"marker {k}" for k in markers], list(markers))
                    self._log_boxes(f"{entity}/tags", [tags[k] * s for k in tags], [f"tag {k}" for k in tags], list(tags))
                if i % 30 == 0:
                    self.progress(label, i, n)
            self.progress(label, n, n)
            self.rec.reset_time()

    def _log_boxes(self, entity: str, corners: list[np.ndarray], labels: list[str], ids: list[int]) -> None:
        """2D boxes around each marker's corners with its id (an empty list
        clears the previous frame's)."""
        b = boxes_from_corners(corners)
        self.rec.log(entity, self.rr.Boxes2D(array=b, array_format=self.rr.Box2DFormat.XYXY, labels=labels, class_ids=ids,
                                             show_labels=True))
        self.res.rows[entity] = self.res.rows.get(entity, 0) + 1

    # -- 3D ---------------------------------------------------------------------------------------
    def _rig(self, rig: dict | None) -> None:
        rr, cfg = self.rr, self.session.config
        if rig is None:
            return
        for name, (T, _) in rig.items():
            self.static(f"world/rig/cameras/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            if name in cfg.external_cameras:
                tag = cfg.external_cameras[name].tag
                T_world_tag = T @ invert(tag.T_tag_cam.as_matrix())
                h = tag.size_m / 2
                self.static(f"world/rig/tags/tag{tag.id}", rr.Transform3D(translation=T_world_tag[:3, 3], mat3x3=T_world_tag[:3, :3]),
                            rr.Boxes3D(half_sizes=[[h, h, 0.0005]], labels=[f"tag {tag.id} ({name})"], fill_mode="solid"))

    def _trajectory(self, entity: str, path: Path, what: str, colour) -> tuple | None:
        rr = self.rr
        tum = self.found.get(path, io.read_tum, what)
        if tum is None:
            return None
        t, xyz, q = tum
        frames = np.rint(t * self._fps_guess(t)).astype(np.int64)
        self.columns(entity, t, rr.Transform3D.columns(translation=xyz, quaternion=q), (ONBOARD_FRAME, frames))
        # Rerun's transforms are float32: the exact pose is kept beside it (float64)
        self.columns(entity, t, rr.AnyValues.columns(**{f"tum_{c}": xyz[:, i] for i, c in enumerate("xyz")},
                                                      **{f"tum_q{c}": q[:, i] for i, c in enumerate("xyzw")}), count=False)
        self.static(entity, rr.TransformAxes3D(axis_length=0.05))
        self.static(f"{entity}_path", rr.LineStrips3D([xyz], colors=[colour], radii=[0.002]))
        return tum

    def _fps_guess(self, t: np.ndarray) -> float:
        d = np.diff(t)
        return 1.0 / float(np.median(d)) if len(d) else 1.0

    def _trajectories(self):
        rr = self.rr
        traj = self._trajectory("world/rig/trajectory/camera", self.out / "trajectory.tum", "fused trajectory", (255, 200, 0))
        self._trajectory("world/rig/trajectory/tcp", self.out / "tcp_trajectory.tum", "TCP trajectory", (255, 120, 0))
        q = self.found.get(self.out / "trajectory_quality.csv", lambda p: io.read_csv(p, ["t", "pos_std_m", "since_update_s"]),
                           "trajectory uncertainty")
        if q is not None:
            self.columns("signals/pos_std_m", q["t"], rr.Scalars.columns(scalars=q["pos_std_m"]))
            if traj is not None and len(traj[0]) == len(q["t"]):
                k = np.arange(0, len(q["t"]), ELLIPSOID_EVERY)
                k = k[np.isfinite(q["pos_std_m"][k])]
                half = np.repeat(ELLIPSOID_SIGMAS * q["pos_std_m"][k, None], 3, axis=1)
                self.columns("world/rig/trajectory/uncertainty", q["t"][k],
                             rr.Ellipsoids3D.columns(centers=traj[1][k], half_sizes=half))
            spans = gap_spans(q["t"], q["since_update_s"])
            if spans:
                ts = np.ravel(spans)
                self.columns("tasks/marker_gaps", ts, rr.StateChange.columns(state=["no marker pose", ""] * len(spans)))
            else:
                self.res.rows["tasks/marker_gaps"] = 0
        gt = self.session.config.groundtruth
        if gt is not None and gt.trajectory:
            self._trajectory("world/rig/groundtruth/camera", self.session.path(gt.trajectory), "ground truth", (200, 200, 200))
        self._slam(traj)
        return traj

    def _slam(self, traj) -> None:
        """ORB-SLAM3's tracked poses, in its own world: aligned onto the fused
        trajectory (Sim(3) for mono, SE(3) with the IMU), as agrumi evaluate does."""
        from .evaluation import associate, umeyama
        from scipy.spatial.transform import Rotation

        rr = self.rr
        for d in SLAM_DIRS:
            p = self.out / d / "camera_trajectory.csv"
            if not p.is_file():
                continue
            s = self.found.get(p, io.read_umi_camera_trajectory, f"ORB-SLAM3 ({d})")
            if s is None or traj is None:
                if traj is None:
                    self.res.notes.append(f"ORB-SLAM3 ({d}) not shown: no fused trajectory to align it to")
                continue
            ok = ~s["is_lost"]
            t, xyz, q = s["timestamp"][ok], np.c_[s["x"], s["y"], s["z"]][ok], np.c_[s["q_x"], s["q_y"], s["q_z"], s["q_w"]][ok]
            i_ref, i_est = associate(traj[0], t)
            if len(i_ref) < 3:
                self.res.notes.append(f"ORB-SLAM3 ({d}) not shown: fewer than 3 tracked frames")
                continue
            R, tr, sc = umeyama(xyz[i_est], traj[1][i_ref], with_scale=d == "slam-mono")
            xyz_w = sc * xyz @ R.T + tr
            q_w = (Rotation.from_matrix(R) * Rotation.from_quat(q)).as_quat()
            entity = f"world/rig/orbslam3/{d.removeprefix('slam-')}"
            self.columns(entity, t, rr.Transform3D.columns(translation=xyz_w, quaternion=q_w))
            self.static(f"{entity}_path", rr.LineStrips3D([xyz_w], colors=[(0, 200, 255)], radii=[0.002]))

    def _marker_poses(self, offsets: dict[str, float]) -> None:
        rr = self.rr
        mp = self.found.get(self.out / "marker_poses.csv", io.read_marker_poses, "marker poses")
        if mp is None:
            return
        names = list(self.session.config.external_cameras)
        for name, d in mp.items():
            ok = d["n_markers"] > 0
            if not ok.any() or name not in offsets:
                continue
            colour = CAMERA_COLOURS[(names.index(name) if name in names else len(names)) % len(CAMERA_COLOURS)]
            xyz = np.c_[d["x"], d["y"], d["z"]][ok]
            self.columns(f"world/rig/marker_poses/{name}", d["t"][ok] + offsets[name],
                         rr.Points3D.columns(positions=xyz, colors=np.tile(colour, (len(xyz), 1)), radii=np.full(len(xyz), 0.003)),
                         (f"{name}_frame", d["frame"][ok]))


# -- reading a recording back -----------------------------------------------------------------
def read_recording(path: str | Path) -> dict[str, list[dict[str, list]]]:
    """{entity path (no leading /): [one {column: values} per chunk]} of an
    ``.rrd``, read with Rerun's own reader (``rerun.chunk.RrdReader``).
    Durations come back as float seconds; image blobs are left out."""
    _rerun()
    from rerun.chunk import RrdReader

    out: dict[str, list[dict[str, list]]] = {}
    for chunk in RrdReader(str(path)).stream():
        b = chunk.to_record_batch()
        cols: dict[str, list] = {}
        for name, col in zip(b.schema.names, b.columns):
            if name.startswith("rerun.controls") or name == "EncodedImage:blob":
                continue
            if str(col.type).startswith("duration"):
                cols[name] = (col.cast("int64").to_numpy(zero_copy_only=False) / 1e9).tolist()
            else:
                cols[name] = col.to_pylist()
        cols["_rows"] = [None] * chunk.num_rows
        out.setdefault(chunk.entity_path.lstrip("/"), []).append(cols)
    return out


def recorded(rec: dict, entity: str, column: str, index: str = SESSION_TIME) -> tuple[np.ndarray, list]:
    """(index values sorted, the column's values in that order) of one entity's
    temporal rows that have ``column``, over all its chunks."""
    t, v = [], []
    for c in rec.get(entity, []):
        if column in c and index in c:
            t += c[index]
            v += c[column]
    order = np.argsort(np.asarray(t, float), kind="stable")
    return np.asarray(t, float)[order], [v[i] for i in order]


def check_recording(rec: dict, session_path: str | Path, every: int = DEFAULT_EVERY) -> list[str]:
    """What a recording read with ``read_recording`` gets wrong against the
    session's files: a stream missing, a frame count or a time that differs
    (1 ns: Rerun's durations are integer nanoseconds), a trajectory value off
    by more than 1e-9, task spans that are not ``segments.json``'s. Empty when
    it all agrees."""
    from .config import load_session
    from .video import VideoReader

    session = load_session(session_path)
    out, cfg = session.output, session.config
    problems: list[str] = []

    def same(entity: str, column: str, t_want: np.ndarray, index: str = SESSION_TIME, tol: float = 1.5e-9) -> list:
        if entity not in rec:
            if f"{entity}: missing" not in problems:
                problems.append(f"{entity}: missing")
            return []
        t, v = recorded(rec, entity, column, index)
        if len(t) != len(t_want):
            problems.append(f"{entity}: {len(t)} rows of {column} on {index}, expected {len(t_want)}")
        elif len(t) and np.max(np.abs(t - t_want)) > tol:
            k = int(np.argmax(np.abs(t - t_want)))
            problems.append(f"{entity}: {index} {t[k]:.9f} where {t_want[k]:.9f} was expected (row {k})")
        return v

    def video(entity: str, path: Path, timeline: str, offset: float | None) -> None:
        with VideoReader(path) as r:
            n, fps = r.n_frames, r.fps
        frames = decimated(n, every)
        same(entity, "EncodedImage:media_type", frames.astype(float), timeline, tol=0)
        if offset is not None:
            same(entity, "EncodedImage:media_type", frames / fps + offset)

    video("onboard/image", session.path(cfg.onboard.video), ONBOARD_FRAME, 0.0)
    rig = io.read_rig_json(rig_path(out)) if rig_path(out).is_file() else {}
    offsets = camera_offsets(io.read_if_present(out / "time_offsets.json", io.read_json)[0],
                             {k: v[1] for k, v in rig.items()})
    for name, cam in cfg.external_cameras.items():
        video(f"world/rig/cameras/{name}/image", session.path(cam.video), f"{name}_frame", offsets.get(name))
    for entity, name in (("world/rig/trajectory/camera", "trajectory.tum"), ("world/rig/trajectory/tcp", "tcp_trajectory.tum")):
        if (out / name).is_file():
            t, xyz, q = io.read_tum(out / name)
            want = np.c_[xyz, q]
            got = [np.asarray(same(entity, f"tum_{c}", t), float).ravel() for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
            if all(len(g) == len(t) for g in got) and len(t):
                err = float(np.max(np.abs(np.c_[tuple(got)] - want)))
                if err > 1e-9:
                    problems.append(f"{entity}: poses differ from {name} by up to {err:.3g}")
    if (out / "segments.json").is_file():
        tasks = io.read_segments(out / "segments.json")["tasks"]
        if tasks:
            labels = same("tasks", "StateChange:state", np.r_[[x["start_time"] for x in tasks], tasks[-1]["end_time"]])
            for x, lab in zip(tasks, labels):
                if not (lab and lab[0].split(":")[0].split(" (")[0] == f"task {x['index']}"):
                    problems.append(f"tasks: the span at {x['start_time']:.3f} s is {lab}, expected task {x['index']}")
    if (out / "signals.csv").is_file():
        sig = io.read_csv(out / "signals.csv", ["t", "width_m"])
        v = np.asarray([x[0] for x in same("signals/width_m", "Scalars:scalars", sig["t"])], float)
        if len(v) == len(sig["t"]) and not np.allclose(v, sig["width_m"], atol=1e-12, equal_nan=True):
            problems.append("signals/width_m: values differ from signals.csv")
    if (out / "marker_poses.csv").is_file():
        for name, d in io.read_marker_poses(out / "marker_poses.csv").items():
            ok = d["n_markers"] > 0
            if name in offsets and ok.any():
                same(f"world/rig/marker_poses/{name}", "Points3D:positions", d["t"][ok] + offsets[name])
    if cfg.groundtruth is not None and cfg.groundtruth.trajectory:
        same("world/rig/groundtruth/camera", "tum_x", io.read_tum(session.path(cfg.groundtruth.trajectory))[0])
    return problems
