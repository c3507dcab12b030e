"""``agrumi export``: each extracted task sample as one training episode.

Two targets: UMI's replay buffer (``dataset.zarr.zip``, what UMI's diffusion
policy trains from, written as UMI's ``07_generate_replay_buffer.py`` writes
it, plus the ``dataset_plan.pkl`` its step 06 would have made, so UMI's own
step 07 can build the buffer from agrumi's segments and trajectories), and a
LeRobotDataset (v3.0 layout).

An episode is one complete task from ``output/segments.json``, every on-board
frame from its start to its end, with the fused TCP pose
(``output/tcp_trajectory.tum``), the calibrated gripper width
(``output/signals.csv``) and the image. A task is dropped, and the report
says why, when it is incomplete, shorter than UMI's minimum, or when the
trajectory's quality (``output/trajectory_quality.csv``) is below the bar.

Images follow UMI: the finger and storage tags inpainted with the median
colour around them, the gripper body (``onboard.mask_polygons``) filled
black, the centre crop of the fisheye (the image height square, for a
square output) resized with INTER_AREA; optionally the mirrors masked or
swapped. Frames are decoded one at a time and written as they come: nothing
holds the session's frames.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from . import io
from .config import Session, load_session
from .errors import InputError
from .progress import ProgressFn, no_progress
from .video import VideoReader

FORMATS = ("umi", "lerobot")
MIRROR_MODES = ("keep", "mask", "swap")

#: UMI's side mirrors on its gripper, left one, in UMI's canonical coordinates
#: (pixels divided by the image height, origin at the centre): the points of
#: umi/common/cv_util.py's get_mirror_canonical_polygon at 2704x2028. The
#: right one is its reflection.
UMI_MIRROR_LEFT = np.array([[540, 1700], [680, 1450], [590, 1070], [290, 1130], [290, 1770], [550, 1770]],
                           float) / 2028.0 - np.array([1352, 1014]) / 2028.0


@dataclass(frozen=True)
class ExportOptions:
    """What makes an episode and how its images look; the defaults are UMI's
    where UMI has one."""

    #: a task whose fused position standard deviation exceeds this anywhere is dropped (m)
    max_pos_std_m: float = 0.01
    #: ... or that goes longer than this without a marker pose (s)
    max_since_update_s: float = 2.0
    #: ... or with more frames outside the marker poses' span (UMI: 10 lost frames)
    max_lost_frames: int = 10
    #: UMI's min_episode_length (frames)
    min_episode_frames: int = 24
    out_res: tuple[int, int] = (224, 224)  # width, height
    compression_level: int = 99
    mirror: str = "keep"  # keep | mask (UMI's --no_mirror) | swap (UMI's --mirror_swap)
    #: the worst trajectory verdict (output/verdicts.json) a task may have and
    #: still be exported: "ok", "suspect" (the default: bad tasks are dropped)
    #: or "bad" (keep every task)
    accept_verdict: str = "suspect"


@dataclass
class Episode:
    """One task of one session, ready to write."""

    session: Session
    task: dict  # its entry in segments.json
    start: int  # first on-board frame
    stop: int  # one past the last
    t: np.ndarray  # (T,) session clock
    tcp_pos: np.ndarray  # (T,3) world frame
    tcp_rotvec: np.ndarray  # (T,3) axis-angle of the TCP's rotation in the world
    width: np.ndarray  # (T,) m, calibrated
    quality: dict

    @property
    def length(self) -> int:
        return self.stop - self.start

    def tcp_pose(self) -> np.ndarray:
        """(T,6) position and axis-angle, UMI's pose vector."""
        return np.concatenate([self.tcp_pos, self.tcp_rotvec], axis=1)


@dataclass
class SessionUsage:
    """How much of a session went into episodes, and why the rest did not."""

    name: str
    available_s: float
    fps: float
    used_s: float = 0.0
    episodes: int = 0
    dropped: list[tuple[int, str]] = field(default_factory=list)  # (task index, reason)


@dataclass
class ExportResult:
    format: str
    path: Path
    episodes: int
    frames: int
    usage: list[SessionUsage]
    plans: list[Path] = field(default_factory=list)  # UMI: each session's dataset_plan.pkl
    seconds_images: float = 0.0

    @property
    def used_ratio(self) -> float:
        avail = sum(u.available_s for u in self.usage)
        return sum(u.used_s for u in self.usage) / avail if avail > 0 else 0.0


# -- the episodes ----------------------------------------------------------------------
def _need(session: Session, name: str, stage: str) -> Path:
    path = session.output / name
    if not path.is_file():
        raise InputError(f"{path}: not found; the export needs the '{stage}' stage first "
                         f"(run 'agrumi {stage} {session.root}')")
    return path


def session_episodes(session: Session, options: ExportOptions) -> tuple[list[Episode], SessionUsage]:
    """The session's tasks that make episodes, and the usage report."""
    seg = io.read_segments(_need(session, "segments.json", "segment"))
    tasks = seg.get("tasks", [])
    fps = float(seg["fps"])
    t_tum, xyz, q = io.read_tum(_need(session, "tcp_trajectory.tum", "track"))
    quality = io.read_csv(_need(session, "trajectory_quality.csv", "track"), ["t", "pos_std_m", "since_update_s"])
    lost = io.read_umi_camera_trajectory(_need(session, "camera_trajectory.csv", "track"))["is_lost"]
    signals = io.read_csv(_need(session, "signals.csv", "segment"), ["frame", "width_m"])
    n = len(signals["frame"])
    if not (len(t_tum) == len(quality["t"]) == len(lost) == n):
        raise InputError(f"{session.output}: tcp_trajectory.tum has {len(t_tum)} rows, trajectory_quality.csv "
                         f"{len(quality['t'])}, camera_trajectory.csv {len(lost)} and signals.csv {n}; expected one "
                         "per on-board frame in each (run 'agrumi track' again after 'agrumi segment')")
    if not tasks:
        raise InputError(f"{session.output / 'segments.json'}: no task segments were found; nothing to export "
                         f"(check 'agrumi segment {session.root}' and its segments.png)")
    width = _fill_gaps(signals["width_m"])
    rotvec = Rotation.from_quat(q).as_rotvec()
    verdicts = _task_verdicts(session)
    usage = SessionUsage(session.config.name, n / fps, fps)
    episodes = []
    for task in tasks:
        k, a, b = int(task["index"]), int(task["start_frame"]), min(int(task["end_frame"]), n)
        why = None
        if not task.get("complete", False):
            why = "incomplete (the recording ends or begins inside it)"
        elif b - a < options.min_episode_frames:
            why = f"{b - a} frames, fewer than {options.min_episode_frames}"
        else:
            n_lost = int(lost[a:b].sum())
            pos_std = float(np.nanmax(quality["pos_std_m"][a:b]))
            gap = _longest_gap(quality["since_update_s"][a:b][~lost[a:b]], fps)  # lost frames are counted above
            if n_lost > options.max_lost_frames:
                why = f"{n_lost} frames outside the marker poses' span (lost), more than {options.max_lost_frames}"
            elif not pos_std <= options.max_pos_std_m:
                why = f"position std up to {pos_std * 1e3:.1f} mm, over {options.max_pos_std_m * 1e3:.1f} mm"
            elif not gap <= options.max_since_update_s:
                why = f"{gap:.2f} s without a marker pose, over {options.max_since_update_s:.2f} s"
            elif k in verdicts and VERDICTS.index(verdicts[k]["verdict"]) > VERDICTS.index(options.accept_verdict):
                why = f"trajectory {verdicts[k]['verdict']}: " + "; ".join(verdicts[k]["reasons"])
        if why is not None:
            usage.dropped.append((k, why))
            continue
        qual = {"max_pos_std_m": pos_std, "max_since_update_s": gap, "lost_frames": n_lost,
                "mean_pos_std_m": float(np.nanmean(quality["pos_std_m"][a:b]))}
        episodes.append(Episode(session, task, a, b, t_tum[a:b], xyz[a:b], rotvec[a:b], width[a:b], qual))
        usage.used_s += (b - a) / fps
        usage.episodes += 1
    return episodes, usage


VERDICTS = ("ok", "suspect", "bad")


def _task_verdicts(session: Session) -> dict[int, dict]:
    """{task index: its entry in output/verdicts.json} (``agrumi track``)."""
    path = _need(session, "verdicts.json", "track")
    return {int(v["index"]): v for v in io.read_json(path).get("tasks", []) if v.get("index") is not None}


def _longest_gap(since: np.ndarray, fps: float) -> float:
    """The longest time without a marker pose, from the per-frame time since
    the last one; frames before the session's first pose (infinite there) count
    up to it, as the smoother carries that pose back to them."""
    finite = np.isfinite(since)
    if not finite.any():
        return np.inf
    return float(max(np.max(since[finite]), np.argmax(finite) / fps))


def _fill_gaps(x: np.ndarray) -> np.ndarray:
    """NaNs (frames where a finger marker was missed) linearly interpolated, as
    UMI's interpolator of the detected widths does."""
    ok = np.isfinite(x)
    if not ok.any():
        return np.zeros_like(x)
    i = np.arange(len(x))
    return np.interp(i, i[ok], x[ok])


# -- the images (pure: arrays in, arrays out) --------------------------------------------
def canonical_to_pixels(coords: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """UMI's canonical coordinates (divided by the height, centred) to pixels."""
    h, w = shape[:2]
    return np.asarray(coords, float) * h + np.array([w, h]) * 0.5


def fill_polygons(img: np.ndarray, polygons: list[np.ndarray], color=(0, 0, 0)) -> np.ndarray:
    """Polygons in canonical coordinates filled in place, as UMI's draw_predefined_mask."""
    for poly in polygons:
        pts = np.round(canonical_to_pixels(poly, img.shape)).astype(np.int32)
        cv2.fillPoly(img, [pts], color=color)
    return img


def inpaint_tag(img: np.ndarray, corners: np.ndarray, scale: float = 1.4, n_samples: int = 16) -> np.ndarray:
    """A tag covered, in place, by the median colour of the border of the tag
    grown by ``scale`` about its centre (UMI's inpaint_tag): a policy should not
    learn from the markers, which the robot will not have."""
    c = np.asarray(corners, float).reshape(4, 2)
    grown = scale * (c - c.mean(axis=0)) + c.mean(axis=0)
    ring = np.vstack([grown, grown[:1]])
    s = np.linspace(0, 4, n_samples)
    k = np.minimum(s.astype(int), 3)
    pts = (ring[k] + (s - k)[:, None] * (ring[k + 1] - ring[k])).astype(np.int32)
    h, w = img.shape[:2]
    colors = img[np.clip(pts[:, 1], 0, h - 1), np.clip(pts[:, 0], 0, w - 1)]
    median = np.median(colors, axis=0).astype(img.dtype)
    cv2.fillPoly(img, [grown.astype(np.int32)], color=median.tolist())
    return img


def crop_resize(img: np.ndarray, out_res: tuple[int, int]) -> np.ndarray:
    """UMI's get_image_transform: the centred crop of the full height with the
    output's aspect, resized with INTER_AREA (which averages, not aliases)."""
    ih, iw = img.shape[:2]
    ow, oh = out_res
    ch, cw = ih, round(ih / oh * ow)
    y0, x0 = (ih - ch) // 2, (iw - cw) // 2
    return cv2.resize(img[y0:y0 + ch, x0:x0 + cw], (ow, oh), interpolation=cv2.INTER_AREA)


def mirror_polygons() -> list[np.ndarray]:
    right = UMI_MIRROR_LEFT * [-1, 1]
    return [UMI_MIRROR_LEFT, right]


def episode_image(frame: np.ndarray, tag_corners: list[np.ndarray], gripper_polygons: list[np.ndarray],
                  options: ExportOptions) -> np.ndarray:
    """One training image from one on-board frame, in UMI's order: tags
    inpainted, gripper (and with mirror 'mask' the mirrors) filled black, crop
    and resize, then with 'swap' the mirrors' contents flipped left-right."""
    img = np.array(frame, copy=True)
    for c in tag_corners:
        inpaint_tag(img, c)
    polys = list(gripper_polygons)
    if options.mirror == "mask":
        polys += mirror_polygons()
    fill_polygons(img, polys)
    out = crop_resize(img, options.out_res)
    if options.mirror == "swap":
        m = fill_polygons(np.ones(out.shape, np.uint8), mirror_polygons())[..., 0] == 0
        out[m] = out[:, ::-1][m]
    return out


def _tag_corners(detections: list[dict], frame: int) -> list[np.ndarray]:
    if frame >= len(detections):
        return []
    return [np.asarray(v["corners"], float).reshape(4, 2) for v in detections[frame]["tag_dict"].values()]


def episode_frames(episodes: list[Episode], options: ExportOptions, progress: ProgressFn = no_progress):
    """(buffer index, image) of every episode frame, in order, session by
    session, each video decoded once from its start to its last episode's end."""
    k, done, total = 0, 0, sum(e.length for e in episodes)
    by_session: dict[Path, list[Episode]] = {}
    for ep in episodes:
        by_session.setdefault(ep.session.root, []).append(ep)
    for eps in by_session.values():
        s = eps[0].session
        det = io.read_tag_detection_pkl(_need(s, "tag_detection.pkl", "segment"))
        polys = [np.asarray(p, float) for p in s.config.onboard.mask_polygons]
        # (frame, buffer index) for each wanted frame; tasks do not overlap
        want = {}
        for ep in eps:
            base = k
            for f in range(ep.start, ep.stop):
                want[f] = base + f - ep.start
            k += ep.length
        last = max(want)
        with VideoReader(s.path(s.config.onboard.video)) as r:
            for f, frame in enumerate(r.frames(threads=1)):
                if f > last:
                    break
                if f in want:
                    yield want[f], episode_image(frame, _tag_corners(det, f), polys, options)
                    done += 1
                    if done % 25 == 0 or done == total:
                        progress("export", done, total)


# -- UMI --------------------------------------------------------------------------------
def umi_lowdim(episodes: list[Episode]) -> dict[str, np.ndarray]:
    """The replay buffer's low-dimensional arrays, one row per step, as UMI's
    step 07 stores them (float32, the demo poses float64)."""
    pos = np.concatenate([e.tcp_pos for e in episodes]).astype(np.float32)
    rot = np.concatenate([e.tcp_rotvec for e in episodes]).astype(np.float32)
    width = np.concatenate([e.width for e in episodes])[:, None].astype(np.float32)
    start = np.concatenate([np.repeat(e.tcp_pose()[:1], e.length, axis=0) for e in episodes])
    end = np.concatenate([np.repeat(e.tcp_pose()[-1:], e.length, axis=0) for e in episodes])
    return {"robot0_eef_pos": pos, "robot0_eef_rot_axis_angle": rot, "robot0_gripper_width": width,
            "robot0_demo_start_pose": start.astype(np.float64), "robot0_demo_end_pose": end.astype(np.float64)}


def write_umi_plan(session: Session, episodes: list[Episode], out_dir: Path | None = None) -> Path:
    """``output/umi/dataset_plan.pkl`` for the session, beside ``demos/<name>/``
    holding links to the on-board video and its ``tag_detection.pkl`` under
    UMI's names, so ``07_generate_replay_buffer.py output/umi -o X.zarr.zip``
    runs on it as on a directory from UMI's own pipeline. ``out_dir``: where
    ``umi/`` is written (a staging folder), default ``output/``; the links are
    relative to where it ends up, ``output/umi``."""
    root = (out_dir or session.output) / "umi"
    demo = root / "demos" / "demo_agrumi"
    final_demo = session.output / "umi" / "demos" / "demo_agrumi"
    demo.mkdir(parents=True, exist_ok=True)
    for name, target in (("raw_video.mp4", session.path(session.config.onboard.video)),
                         ("tag_detection.pkl", session.output / "tag_detection.pkl")):
        link = demo / name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(os.path.relpath(target, final_demo))  # relative: the session folder can move
    plan = []
    for e in episodes:
        pose = e.tcp_pose()
        plan.append({"episode_timestamps": e.t.astype(np.float64),
                     "grippers": [{"tcp_pose": pose, "gripper_width": e.width.astype(np.float64),
                                   "demo_start_pose": pose[0].copy(), "demo_end_pose": pose[-1].copy()}],
                     "cameras": [{"video_path": "demo_agrumi/raw_video.mp4", "video_start_end": (e.start, e.stop)}]})
    path = root / "dataset_plan.pkl"
    io.write_umi_dataset_plan(path, plan)
    return path


# -- the command -------------------------------------------------------------------------
def _check_output(out: Path, sessions: list[Session], fmt: str) -> None:
    """The output must not be, replace or contain any session's inputs."""
    o = out.resolve()
    for s in sessions:
        reads = [s.path(s.config.onboard.video), s.root / "session.yaml", s.output / "umi" / "dataset_plan.pkl"]
        reads += [s.output / n for n in ("segments.json", "signals.csv", "tag_detection.pkl", "tcp_trajectory.tum",
                                         "trajectory_quality.csv", "camera_trajectory.csv")]
        if o in {p.resolve() for p in reads} or s.root.resolve().is_relative_to(o) or (
                fmt == "lerobot" and o in (s.output.resolve(), (s.output / "umi").resolve())):
            raise InputError(f"{out}: the output would overwrite an input of the session {s.root}; choose another path")


def run_export(session_paths: list[str | Path], out: str | Path, fmt: str = "umi", options: ExportOptions = ExportOptions(),
               progress: ProgressFn = no_progress) -> ExportResult:
    """Every usable task of every session as one episode in ``out``."""
    import time

    if fmt not in FORMATS:
        raise InputError(f"--format: '{fmt}' is not one of {', '.join(FORMATS)}")
    if options.mirror not in MIRROR_MODES:
        raise InputError(f"--mirror: '{options.mirror}' is not one of {', '.join(MIRROR_MODES)}")
    if not session_paths:
        raise InputError("export: give at least one session")
    out = Path(out)
    sessions = [load_session(p) for p in session_paths]
    _check_output(out, sessions, fmt)
    # before the long work: the dataset's folder and every session's output/
    io.check_can_write(out, "dataset", folder=(fmt == "lerobot"))
    io.remove_leftovers(out.parent)
    if fmt == "umi":
        for s in sessions:
            io.check_can_write(s.output / "umi", "UMI plan", folder=True)
    if fmt == "lerobot":
        io.check_lerobot_target(out)
    episodes, usage = [], []
    for s in sessions:
        e, u = session_episodes(s, options)
        episodes += e
        usage.append(u)
    if len({round(u.fps, 3) for u in usage}) > 1:
        # one dataset has one rate (UMI's step 06 stops on this too)
        raise InputError("export: the sessions' on-board videos have different frame rates ("
                         + ", ".join(f"{s.root}: {u.fps:g}" for s, u in zip(sessions, usage)) + "); export them separately")
    if not episodes:
        why = "; ".join(f"{u.name} task {k}: {r}" for u in usage for k, r in u.dropped)
        raise InputError(f"{out}: no task is usable as an episode ({why})")
    total = sum(e.length for e in episodes)
    res = ExportResult(fmt, out, len(episodes), total, usage)
    t0 = time.perf_counter()
    if fmt == "umi":
        with contextlib.ExitStack() as stack:
            # each session's plan is staged and moved into place only once the
            # replay buffer is complete: a killed export leaves the last plans
            for s in sessions:
                mine = [e for e in episodes if e.session is s]
                if mine:
                    stage = stack.enter_context(io.staged_outputs(s.output, "export", owned=("umi",)))
                    res.plans.append(s.output / write_umi_plan(s, mine, stage).relative_to(stage))
            _write_replay_buffer(out, episodes, options, progress)
    else:
        io.write_lerobot(out, episodes, episode_frames(episodes, options, progress), options)
    res.seconds_images = time.perf_counter() - t0
    progress("export", total, total)
    return res


def _write_replay_buffer(out: Path, episodes: list[Episode], options: ExportOptions, progress: ProgressFn) -> None:
    w = io.UmiReplayBufferWriter(out, [e.length for e in episodes], umi_lowdim(episodes),
                                 (options.out_res[1], options.out_res[0], 3), options.compression_level)
    try:
        for i, img in episode_frames(episodes, options, progress):
            w.write_image(i, img)
    except BaseException:
        w.abort()
        raise
    w.close()
