"""ORB-SLAM3 on the on-board video (``agrumi slam``): the paper's baseline, run
by agrumi itself, as UMI runs it.

UMI builds a map first (``02_create_map.py``: ORB-SLAM3 over a mapping video,
the atlas saved), then localises each demonstration against it
(``03_batch_slam.py``, with its fork's ``LocalizeMonocular``). With one
continuous session the mapping video is the session itself, and the same
effect comes from one ORB-SLAM3 fed the video twice: the first lap builds
the map; at the second lap's first frame the camera jumps back to the
session's start, ORB-SLAM3 loses the track and relocalises in the map it
built, then tracks every frame again against it, with the keyframes of the
whole session behind it. (Saving the atlas and loading it in a second
process, as UMI does, worked but did not serve: stock ORB-SLAM3 starts a new,
empty map after a load and relocalises only in that one, so the second pass
began from scratch again; with an IMU it died on its first frame.)

Each pass runs in a spawned child process: ORB-SLAM3 is C++ and can die
(a segfault, an ``exit()`` on a bad vocabulary). The child streams every
frame's result to the parent as it goes, so a death becomes one line saying
where it died, and the frames it tracked are written, never lost.

``pyorbslam3`` is GPL-3.0: it is imported in the child only, never by the
rest of agrumi, and it is the optional extra ``agrumi[slam]``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import io
from .config import Session, load_session
from .errors import AgrumiError, InputError
from .progress import ProgressFn, no_progress

#: Why mono-inertial keeps resetting its maps (docs/benchmarks.md, "ORB-SLAM3
#: in the loop"): ORB-SLAM3's own rules for a map whose IMU is new. Until its
#: second inertial BA (LOG_EVENTS) a loss resets the map, and before the IMU
#: is initialised a frame needs 50 inliers (Tracking::TrackLocalMap;
#: mono 30): the quick sessions' maps mostly end so
#: (hand runs on quick seed 10, one lap: 28 resets, each after "Fail to track
#: local map!"; 3.8 % of the monocular run's frames tracked under 50 points; at
#: 2500 features 14 resets). Once it is initialised, and for the first 10 s of
#: moving time, two keyframe steps adding up to under 2 cm reset the map
#: ("Not enough motion for initializing", LocalMapping::Run): a picker who
#: pauses to grasp or release does that. The state at the end of a run alone
#: said "never initialised"; the child now records it per frame.
MODES = ("mono-inertial", "mono")
#: frames are fed no faster than this many frame periods apart. ORB-SLAM3 maps
#: in threads beside its tracking; on 2 cores at the video's own rate (1) its
#: mapping fell behind. A quick session's two tasks in hand runs (Sim(3), one
#: pass, the machine loaded alike): 206 and 123 mm at 1, 221 and 12 mm at 3; mapped
#: first at 3 (the atlas design, before the two laps), 59 and 4 mm. Where the first
#: task fails, the early map is wrong: scales (Sim(3) per window) of 7 and 58
#: over the 140 frames after the map's start on quick seed 10, 48.7 after, where
#: it was within 2-4 mm
DEFAULT_PACE = 3.0
#: the size UMI runs ORB-SLAM3 at (its ``*_720.yaml`` settings). Below it the
#: monocular map can be wrong throughout: hand runs on quick seed 0, per task
#: Sim(3) 405 and 474 mm at 480x360, the first untracked and the second 305
#: mm at 640x480, 3.2 and 1.8 mm at 960x720 (benchmarks/slam.py
#: --onboard-size: docs/benchmarks.md). With the mapping lap played forwards
#: the first task could stay wrong at 960x720: hand runs on quick seed 1, its
#: Sim(3) 69.1, 73.1 mm and untracked (paces 1, 3, 1; the second task 1.0,
#: 0.8, 17.7 mm), and 66.9, 68.1 mm with a third lap over the video before
#: the kept one (the second 0.6, 0.8 mm): more laps were not the cure. Why,
#: from that run's trajectory aligned in 1 s windows: every window fits to
#: 0.3-4.3 mm, but the map's scale is 3.39, 3.65, 3.15 in the first three
#: seconds (the approach to the first apple) and 2.91-2.92 from the fourth
#: on. The map's start had another scale than the rest, which no lap or loop
#: closure put right; one alignment per task cannot absorb it. MAP_BACKWARDS
#: is the cure
UMI_SLAM_SIZE = (960, 720)
#: monocular, the mapping lap plays the video from its last frame to its
#: first, so the map begins at the session's end and has grown over the whole
#: session by the time it reaches the first task's frames; the kept lap then
#: starts where the mapping lap stopped, at frame 0, with no jump to
#: relocalise across. Played forwards, the map began at the approach to the
#: first apple and kept that start's other scale (UMI_SLAM_SIZE). Hand runs
#: at 960x720, pace 3, per task Sim(3): quick seed 1, 0.8 and 0.8 mm (forwards
#: 67-73 and 1 mm); seed 0, 1.1 and 0.9 mm, all frames tracked (forwards 48.7
#: mm at 55 % and 3.1 mm); seed 2, 0.8 and 0.9 (forwards 79.1 and 1.0); seed
#: 3, 1.8 and 1.1, and 189.7 and 1.5 in a run beside a test suite (forwards
#: none of its frames tracked: it starts with 5 s of the camera nearly
#: still); seed 4, 1.3 and 1.2 (forwards 47.2 at 56 % and 1.1); seed 10, 1.4
#: and 1.5 mm. benchmarks/slam.py --modes mono:forwards mono:backwards
#: compares the two (docs/benchmarks.md). Not with an IMU (not tried): played
#: backwards, a gyro's bias changes sign and the velocity jumps where the
#: laps meet, which ORB-SLAM3's preintegration cannot take
MAP_BACKWARDS = True
DEFAULT_FEATURES = 1250
#: seconds of session clock between the mapping lap's last frame and the second
#: lap's first: ORB-SLAM3 needs increasing timestamps, and with an IMU it
#: resets the active map at a jump of more than 1 s (Tracking::Track)
LAP_GAP_S = 0.5
#: ORB-SLAM3's Tracking::eTrackingState values
STATE_NOT_INITIALIZED, STATE_OK, STATE_RECENTLY_LOST, STATE_LOST, STATE_OK_KLT = 1, 2, 3, 4, 5
TRACKED_STATES = (STATE_OK, STATE_OK_KLT)
#: each mode has its folder, so both can be compared: output/slam-mono/, output/slam-mono-inertial/
OUTPUTS = ("camera_trajectory.csv", "slam_frames.csv", "slam.json")


def output_folder(mode: str) -> str:
    return f"slam-{mode}"


def finished_runs(output: Path) -> list[str]:
    """The modes ``agrumi slam`` has written a run of into ``output`` (its
    trajectory and its slam.json), in MODES' order: what evaluate compares."""
    return [m for m in MODES if all((output / output_folder(m) / n).is_file() for n in ("camera_trajectory.csv", "slam.json"))]


#: a test hook: the child kills itself with SIGSEGV after this many frames,
#: as ORB-SLAM3 does when it crashes (tests/test_slam.py)
CRASH_ENV = "AGRUMI_SLAM_TEST_CRASH_AFTER"


class SlamError(AgrumiError):
    """ORB-SLAM3 died or could not start; the message says where and what was kept."""


# -- pure helpers ---------------------------------------------------------------------------
def imu_chunks(t_imu: np.ndarray, t_frames: np.ndarray) -> np.ndarray:
    """(N+1,) bounds: frame i gets the IMU samples ``bounds[i]:bounds[i+1]``, those
    with times in (t_{i-1}, t_i], as ORB-SLAM3 preintegrates between frames. The
    first frame gets those of one frame period before it: ORB-SLAM3 warns on a
    frame with none (and died on one after loading an atlas, when agrumi slam
    still loaded one)."""
    hi = np.searchsorted(t_imu, t_frames, side="right")
    dt = t_frames[1] - t_frames[0] if len(t_frames) > 1 else 0.0
    first = np.searchsorted(t_imu, t_frames[0] - dt, side="right")
    return np.concatenate([[min(first, hi[0])], hi])


def fill_masked(gray: np.ndarray, mask: np.ndarray, size: int = 31) -> np.ndarray:
    """The masked pixels filled with the scene around them, blurred (a
    normalised box filter), not blanked: a black polygon's corners are
    features fixed in the image, which ORB-SLAM3 tracked as scene points and
    so read the camera as still; a fill that follows the scene moves with it.
    (Noise instead made ORB-SLAM3 die in its map initialisation.)"""
    import cv2

    keep = (~mask).astype(np.float32)
    num = cv2.blur(gray.astype(np.float32) * keep, (size, size))
    den = cv2.blur(keep, (size, size))
    far = den < 1e-3  # deep inside a large mask: a wider pass reaches the scene
    if far.any():
        wide = (size * 5, size * 5)
        num = np.where(far, cv2.blur(num, wide), num)
        den = np.where(far, cv2.blur(den, wide), den)
    fill = np.clip(num / np.maximum(den, 1e-6), 0, 255).astype(np.uint8)
    return np.where(mask, fill, gray)


def map_indices(state: np.ndarray) -> np.ndarray:
    """Which of ORB-SLAM3's maps each frame is in: a new map starts each time the
    tracker is back to NOT_INITIALIZED after it had tracked (a reset, or a new
    map in the atlas after a loss). Poses of different maps are in different frames."""
    out = np.zeros(len(state), np.int64)
    k, tracked_since = 0, False
    for i, s in enumerate(state):
        if s in TRACKED_STATES:
            tracked_since = True
        elif s == STATE_NOT_INITIALIZED and tracked_since:
            k, tracked_since = k + 1, False
        out[i] = k
    return out


@dataclass
class PassResult:
    """One ORB-SLAM3 pass over the video: per frame, the state, T_world_cam
    (NaN where not tracked), tracked map points and the time of the track call."""

    state: np.ndarray
    T_wc: np.ndarray
    n_points: np.ndarray
    ms: np.ndarray
    done: int = 0  # frames the child reported
    error: str | None = None  # why the child stopped early, or None
    #: per frame, True where the map it was tracked in had its IMU initialised (None: no IMU)
    imu_init: np.ndarray | None = None

    @property
    def tracked(self) -> np.ndarray:
        # every element: with an IMU ORB-SLAM3 has returned a pose with a NaN translation
        return np.isin(self.state, TRACKED_STATES) & np.isfinite(self.T_wc).all(axis=(1, 2))


@dataclass(frozen=True)
class SlamJob:
    video: str
    settings: str
    vocabulary: str
    workdir: str
    log: str
    trajectory: str  # where the child saves ORB-SLAM3's own trajectory (EuRoC), in workdir
    inertial: bool
    t_frames: np.ndarray
    laps: int  # 2: a mapping lap, then the lap whose poses are kept; 1: one lap
    imu: np.ndarray | None  # (M, 7) rows [t, gx, gy, gz, ax, ay, az], session clock
    T_imu_cam: np.ndarray
    mask: np.ndarray | None  # (H, W) bool: pixels blanked (the gripper)
    crash_after: int | None = None
    frame_period_s: float = 0.0  # the least time between two frames (0: as fast as it goes)
    #: the mapping lap, if there is one (laps == 2), plays the video backwards: see MAP_BACKWARDS
    map_backwards: bool = False

    def backwards(self, lap: int) -> bool:
        """Whether lap ``lap`` plays the video backwards: only a mapping lap does."""
        return self.map_backwards and self.laps > 1 and lap == 0


# -- the child --------------------------------------------------------------------------------
def lap_offset(lap: int, t_frames: np.ndarray) -> float:
    """Session time added to lap ``lap``'s frame (and IMU) times: ORB-SLAM3 needs them increasing."""
    span = float(t_frames[-1] - t_frames[0]) if len(t_frames) else 0.0
    return lap * (span + LAP_GAP_S)


def lap_times(lap: int, t_frames: np.ndarray, backwards: bool = False) -> np.ndarray:
    """The time ORB-SLAM3 is given with each frame (indexed by frame) in lap
    ``lap``. Played backwards, the last frame comes first at the lap's start
    and frame 0 last at its end, so the times still increase as played."""
    t = t_frames[0] + t_frames[-1] - t_frames if backwards else t_frames
    return t + lap_offset(lap, t_frames)


def _child(job: SlamJob, conn) -> None:
    """Run ORB-SLAM3 over the video ``job.laps`` times, sending [(lap, frame,
    state, T_wc or None, points, ms), ...] batches, then ("done", info)."""
    # ORB-SLAM3 prints a great deal to stdout: into the log, away from the user's terminal
    fd = os.open(job.log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.chdir(job.workdir)  # whatever ORB-SLAM3 writes by itself lands in the scratch folder
    import pyorbslam3 as pos

    from .video import VideoReader

    sensor = pos.Sensor.IMU_MONOCULAR if job.inertial else pos.Sensor.MONOCULAR
    slam = pos.Slam(job.vocabulary, job.settings, sensor)
    # each lap's IMU and frame times move by the same offset: the same chunks
    bounds = imu_chunks(job.imu[:, 0], job.t_frames) if job.inertial else None
    batch: list = []
    n = len(job.t_frames)
    t_last = time.perf_counter()
    for lap in range(job.laps):
        off = lap_offset(lap, job.t_frames)
        times = lap_times(lap, job.t_frames, job.backwards(lap))
        if lap:
            conn.send(batch)
            batch = []
            conn.send(("lap", lap))
            time.sleep(1.0)  # let local mapping finish the first lap's last keyframes
        # decoded and masked again each lap: holding the frames would grow with the session
        with VideoReader(job.video) as r:
            frames = r.frames_reversed(gray=True, threads=1) if job.backwards(lap) else enumerate(r.frames(gray=True, threads=1))
            for i, img in frames:
                if i >= n:
                    if job.backwards(lap):
                        continue  # frames past the clock's: the lap starts at the last frame it has
                    break
                if job.crash_after is not None and lap == job.laps - 1 and i >= job.crash_after:
                    conn.send(batch)
                    os.kill(os.getpid(), signal.SIGSEGV)
                img = np.array(img)  # the decoder's buffer is read-only
                if job.mask is not None:
                    img = fill_masked(img, job.mask)
                chunk = None
                if job.inertial:
                    chunk = job.imu[bounds[i]:bounds[i + 1]].copy()
                    chunk[:, 0] += off
                t0 = time.perf_counter()
                res = slam.track_monocular(img, float(times[i]), imu=chunk)
                ms = (time.perf_counter() - t0) * 1e3
                if job.frame_period_s > 0:
                    # ORB-SLAM3 maps in threads beside tracking and expects frames
                    # no faster than a camera gives them (its examples sleep so):
                    # frames fed faster outrun the mapping and lose the track
                    rest = job.frame_period_s - (time.perf_counter() - t_last)
                    if rest > 0:
                        time.sleep(rest)
                t_last = time.perf_counter()
                T = np.asarray(res.pose_wc, float) if res.pose_valid else None
                # per frame, since ORB-SLAM3 may initialise the IMU and then reset that map
                # (docs/benchmarks.md): the state at the end alone said "never"
                imu_ok = bool(job.inertial and slam.time_from_imu_init() > 0)
                batch.append((lap, i, int(res.state), T, int(res.num_tracked_points), ms, imu_ok))
                if len(batch) >= 30:
                    conn.send(batch)
                    batch = []
    conn.send(batch)
    conn.send(("shutdown", None))
    time.sleep(1.0)  # let local mapping and loop closing finish the last keyframes
    slam.shutdown()
    # every frame again, relative to its keyframe after the last optimisations
    # and merges, in the frame of the largest map (ORB-SLAM3 may die here when
    # that map has no keyframes: the per-frame results are already sent)
    conn.send(("saving", None))
    info: dict = {}
    try:
        slam.save_trajectory_euroc(str(Path(job.workdir) / job.trajectory))
    except RuntimeError as e:  # pyorbslam3 turns some C++ exceptions into this
        info["save_failed"] = f"ORB-SLAM3 could not save its trajectory ({e})"
    conn.send(("done", info))
    conn.close()


def run_laps(job: SlamJob, labels: tuple[str, ...], progress: ProgressFn = no_progress) -> tuple[list[PassResult], dict]:
    """Every lap of ``job`` in one spawned child, one PassResult per lap begun
    (named ``labels``). A child that dies leaves the lap it was in with
    ``error`` set and the frames it sent; never an exception here."""
    n = len(job.t_frames)

    def blank() -> PassResult:
        return PassResult(np.zeros(n, np.int64), np.full((n, 4, 4), np.nan), np.zeros(n, np.int64), np.full(n, np.nan),
                          imu_init=np.zeros(n, bool) if job.inertial else None)

    laps: list[PassResult] = [blank()]
    info: dict = {}
    done = False  # the child said "done": it ended on its own (info may be empty)
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(job, child), daemon=True, name="agrumi-orbslam3")
    proc.start()
    child.close()
    stage = "tracking"
    progress(f"slam: {labels[0]}", 0, n)
    try:
        while True:
            try:
                msg = parent.recv()
            except EOFError:
                break
            if isinstance(msg, tuple) and msg[0] == "lap":
                laps.append(blank())
                progress(f"slam: {labels[msg[1]]}", 0, n)
                continue
            if isinstance(msg, tuple) and msg[0] in ("shutdown", "saving"):
                stage = msg[0]
                continue
            if isinstance(msg, tuple) and msg[0] == "done":
                info, done = msg[1], True
                break
            for lap, i, s, T, pts, ms, imu_ok in msg:
                res = laps[lap]
                res.state[i], res.n_points[i], res.ms[i] = s, pts, ms
                if res.imu_init is not None:
                    res.imu_init[i] = imu_ok
                if T is not None:
                    res.T_wc[i] = T
                res.done += 1
            if msg:
                progress(f"slam: {labels[len(laps) - 1]}", laps[-1].done, n)
    finally:
        proc.join(timeout=60)
        if proc.is_alive():
            proc.kill()
            proc.join()
        parent.close()
    if not done:
        code = proc.exitcode
        how = f"signal {-code} ({signal.Signals(-code).name})" if code is not None and code < 0 else f"exit code {code}"
        where = {"shutdown": "while shutting down", "saving": "while saving its trajectory",
                 "tracking": f"after {laps[-1].done} of {n} frames played from the last" if job.backwards(len(laps) - 1)
                 else f"at frame {laps[-1].done} of {n}"}[stage]
        msg = f"ORB-SLAM3 died in the {labels[len(laps) - 1]} pass {where}, {how}"
        last = _last_line(Path(job.log))
        if last:
            msg += f" (its last words: '{last}')"
        if stage == "saving":
            info = {"save_failed": msg}  # every frame was reported: the tracking poses stand
        else:
            laps[-1].error = f"{msg}; its log: {job.log}"
    saved = Path(job.workdir) / job.trajectory
    if saved.is_file():
        info["saved_poses"] = [use_saved_trajectory(res, saved, lap_times(k, job.t_frames, job.backwards(k)),
                                                    job.T_imu_cam if job.inertial else None) for k, res in enumerate(laps)]
    return laps, info


def _last_line(log: Path) -> str:
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1][:200] if lines else ""


def use_saved_trajectory(res: PassResult, path: Path, t_frames: np.ndarray, T_imu_cam: np.ndarray | None) -> int:
    """Replace the tracking-time poses with ORB-SLAM3's saved trajectory (EuRoC:
    ``t_ns x y z qx qy qz qw``, the camera, or with an IMU the body, in the
    largest map after every optimisation and merge). Frames not in it (lost, or
    in another map) are no longer tracked: their poses are in another frame."""
    from scipy.spatial.transform import Rotation

    rows = []
    for line in path.read_text().splitlines():
        f = line.replace(",", " ").split()
        if len(f) == 8 and not line.startswith("#"):
            rows.append([float(v) for v in f])
    if not rows:
        return 0
    a = np.array(rows)
    t = a[:, 0] * 1e-9
    order = np.argsort(t_frames, kind="stable")  # a lap played backwards has its times decreasing by frame
    ts = t_frames[order]
    i = np.searchsorted(ts, t)
    i = np.clip(i, 0, len(ts) - 1)
    j = np.clip(i - 1, 0, len(ts) - 1)
    i = np.where(np.abs(ts[j] - t) < np.abs(ts[i] - t), j, i)
    keep = np.abs(ts[i] - t) < 1e-4
    i = order[i]
    T = np.tile(np.eye(4), (int(keep.sum()), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(a[keep, 4:8]).as_matrix()
    T[:, :3, 3] = a[keep, 1:4]
    if T_imu_cam is not None:
        T = T @ T_imu_cam  # T_world_body T_body_cam
    res.T_wc[:] = np.nan
    res.T_wc[i[keep]] = T
    return int(keep.sum())


# -- the vocabulary -----------------------------------------------------------------------------
#: the training's parameters (k, L as DBoW2's ORBvoc.txt; frames and features
#: enough for ~10^5 descriptors, which trains in seconds)
VOCAB_PARAMS = {"k": 10, "levels": 5, "every_s": 0.1, "n_features": 1000, "seed": 0}


def official_vocabulary() -> Path | None:
    """ORB-SLAM3's ORBvoc.txt where pyorbslam3 keeps it ($PYORBSLAM3_VOCAB or its
    cache), without downloading it."""
    try:
        from pyorbslam3 import vocabulary_path

        return Path(vocabulary_path(download=False))
    except (ImportError, FileNotFoundError):
        return None


def train_vocabulary_from_videos(videos: list[tuple[Path, list]], out: Path | None = None, progress: ProgressFn = no_progress,
                                 **params) -> tuple[Path, dict]:
    """A DBoW2 vocabulary from the ORB features of ``videos`` ([(video,
    mask_polygons)]: the gripper blanked, as ORB-SLAM3 sees it), every
    ``every_s`` seconds. Cached by content (the videos' bytes and the
    parameters): training the same videos again reads the cache. Returns (path,
    info); with ``out`` the vocabulary is also written there."""
    from . import vocabulary as vb
    from .segment import mask_image
    from .video import VideoReader

    p = {**VOCAB_PARAMS, **params}
    hashes = [io.sha256_file(Path(v)) for v, _ in videos]
    cached = io.cached_vocabulary_path(io.cache_key(hashes, p))
    info = {"source": "trained", "trained_on": [str(v) for v, _ in videos], "parameters": p, "cache": str(cached)}
    if not cached.is_file():
        descs, images = [], []
        for vi, (video, polygons) in enumerate(videos):
            with VideoReader(video) as r:
                step = max(1, int(round(p["every_s"] * r.fps)))
                mask = mask_image(r.width, r.height, polygons)
                total = r.n_frames
                for i, img in enumerate(r.frames(gray=True)):
                    if i % step:
                        continue
                    d = vb.orb_descriptors(np.asarray(img), p["n_features"], mask)
                    descs.append(d)
                    images.append(np.full(len(d), len(images)))
                    progress(f"vocabulary: features {vi + 1}/{len(videos)}", i + 1, total)
        if not descs or sum(len(d) for d in descs) < p["k"] ** 2:
            raise InputError(f"{videos[0][0]}: too few ORB features to train a vocabulary "
                             f"({sum(len(d) for d in descs)}; expected at least {p['k'] ** 2})")
        progress("vocabulary: training", 0, 1)
        voc = vb.train_vocabulary(np.concatenate(descs), np.concatenate(images), k=p["k"], levels=p["levels"], seed=p["seed"])
        io.make_dirs(cached.parent, "vocabulary cache")
        io.write_dbow2_text(cached, voc)
        progress("vocabulary: training", 1, 1)
    if out is not None:
        io.write_text(out, cached.read_text())
    return cached, info


def train_session_vocabulary(sessions: list[str | Path], out: str | Path, progress: ProgressFn = no_progress,
                             **params) -> tuple[Path, dict]:
    """``agrumi vocabulary``: one vocabulary from several sessions' on-board videos."""
    out = Path(out)
    io.check_can_write(out, "vocabulary")
    videos = []
    for sp in sessions:
        s = load_session(sp, needs="onboard")
        videos.append((s.path(s.config.onboard.video), s.config.onboard.mask_polygons))
    return train_vocabulary_from_videos(videos, out, progress, **params)


#: the simulated session whose frames train the demo's vocabulary: another
#: session than the one tracked, kept in the cache beside the vocabularies
DEMO_VOCABULARY_PRESET = "quick"


def demo_vocabulary(seed: int, progress: ProgressFn = no_progress) -> Path:
    """``agrumi demo --slam``'s vocabulary: ORBvoc.txt when pyorbslam3 has it,
    else one trained on a quick session of another seed than the demo's,
    simulated once into the cache."""
    off = official_vocabulary()
    if off is not None:
        return off
    from .sim.session import simulate

    folder = io.vocabulary_cache_dir() / "sessions" / f"{DEMO_VOCABULARY_PRESET}-seed{seed + 1000}"
    if not (folder / "session.yaml").is_file():
        simulate(folder, DEMO_VOCABULARY_PRESET, seed=seed + 1000, overwrite=True, progress=progress)
    s = load_session(folder, needs="onboard")
    path, _ = train_vocabulary_from_videos([(s.path(s.config.onboard.video), s.config.onboard.mask_polygons)], progress=progress)
    return path


def resolve_vocabulary(session: Session, vocabulary: str | Path | None, progress: ProgressFn = no_progress) -> tuple[Path, dict]:
    """The vocabulary ORB-SLAM3 loads: the one given, else the official
    ORBvoc.txt if pyorbslam3 has it, else one trained on this session's frames
    (cached; optimistic, and said so)."""
    if vocabulary is not None:
        # absolute: the child runs in its own scratch folder
        p = Path(vocabulary).resolve()
        io.read_dbow2_header(p)  # a wrong file is one line here, not an exit() inside ORB-SLAM3
        return p, {"source": "given", "path": str(p)}
    off = official_vocabulary()
    if off is not None:
        return off, {"source": "ORBvoc.txt", "path": str(off)}
    cfg = session.config.onboard
    path, info = train_vocabulary_from_videos([(session.path(cfg.video), cfg.mask_polygons)], progress=progress)
    return path, {**info, "path": str(path), "trained_on_this_session": True}


# -- the session ------------------------------------------------------------------------------
@dataclass
class SlamResult:
    mode: str
    passes: dict[str, dict] = field(default_factory=dict)
    outputs: list[Path] = field(default_factory=list)
    tracked_fraction: float = 0.0
    map_resets: int = 0
    ms_per_frame: float = float("nan")
    warnings: list[str] = field(default_factory=list)


#: how much a finger marker's quad is grown about its centre to cover the finger
#: plate it is printed on
FINGER_GROW = 2.0


def finger_mask(detections: list[dict], ids: tuple[int, ...], width: int, height: int, grow: float = FINGER_GROW) -> np.ndarray:
    """(H, W) bool: every place the finger markers were seen (``agrumi segment``'s
    tag_detection.pkl), each quad grown ``grow`` times about its centre. The
    fingers move with the camera, sliding as the jaw opens: the union of where
    they went is what ORB-SLAM3 must not see."""
    import cv2

    m = np.zeros((height, width), np.uint8)
    for d in detections:
        for i in ids:
            tag = d["tag_dict"].get(i)
            if tag is None:
                continue
            c = np.asarray(tag["corners"], float).reshape(-1, 2)
            c = c.mean(axis=0) + grow * (c - c.mean(axis=0))
            cv2.fillConvexPoly(m, np.round(c).astype(np.int32), 255)
    return m > 0


#: a feature found at the same place (within STATIC_CELL_PX) in at least
#: STATIC_SHARE of STATIC_FRAMES frames spread over the video is fixed to the
#: camera: the scene moves, so its features rarely come back to one pixel
STATIC_FRAMES, STATIC_CELL_PX, STATIC_SHARE, STATIC_GROW_PX = 40, 2, 0.25, 7


def static_features(frames: list[np.ndarray], mask: np.ndarray | None, cell: int = STATIC_CELL_PX,
                    share: float = STATIC_SHARE, grow_px: int = STATIC_GROW_PX) -> np.ndarray:
    """(H, W) bool: where ORB finds a feature again and again in frames spread
    over the video, that is on something that moves with the camera: the
    finger tips, the housing's edges, the lens' rim, corners of the mask
    itself. ORB-SLAM3 tracks such features as if they were scene points and
    turns the camera too little (in a hand run on a quick session it turned 42 %
    of the true angle with the fingers masked alone)."""
    import cv2

    h, w = frames[0].shape
    orb = cv2.ORB_create(2000, 1.2, 8, 19, 0, 2, cv2.ORB_HARRIS_SCORE, 31, 20)
    keep = None if mask is None else np.where(mask, 0, 255).astype(np.uint8)
    counts = np.zeros((h // cell + 1, w // cell + 1), np.int32)
    for f in frames:
        pts = np.array([k.pt for k in orb.detect(f, keep)], float).reshape(-1, 2)
        hit = np.zeros_like(counts, bool)
        hit[(pts[:, 1] // cell).astype(int), (pts[:, 0] // cell).astype(int)] = True
        counts += hit
    static = (counts >= share * len(frames)).astype(np.uint8)
    big = cv2.resize(static, (static.shape[1] * cell, static.shape[0] * cell), interpolation=cv2.INTER_NEAREST)[:h, :w]
    big = cv2.dilate(big, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1, 2 * grow_px + 1)))
    return big > 0


def _spread_frames(video: Path, n: int = STATIC_FRAMES) -> list[np.ndarray]:
    from .video import VideoReader

    with VideoReader(video) as r:
        keep = set(np.linspace(0, max(r.n_frames - 1, 0), min(n, max(r.n_frames, 1))).astype(int).tolist())
        return [np.array(img) for i, img in enumerate(r.frames(gray=True)) if i in keep]


def slam_mask(session: Session, width: int, height: int) -> tuple[np.ndarray, str]:
    """(H, W) bool, the pixels hidden from ORB-SLAM3 (pyorbslam3 takes no mask;
    ``fill_masked`` covers them), and what they are: the session's mask
    polygons (the housing), everywhere ``segment`` saw the finger markers, and
    features fixed in the image. Features on what moves with the camera, the
    fingers' ArUco markers above all, hold ORB-SLAM3's camera still. (The
    fingers' whole 3D box, which agrumi's optical flow leaves out, hid too
    much: in a hand run 26 % of the paper session tracked, against 97 %.)"""
    from .segment import mask_image

    cfg = session.config
    m = mask_image(width, height, cfg.onboard.mask_polygons)
    m = np.zeros((height, width), bool) if m is None else m > 0
    pkl = session.output / "tag_detection.pkl"
    if pkl.is_file():
        ids = (cfg.gripper.left_finger.id, cfg.gripper.right_finger.id)
        m |= finger_mask(io.read_tag_detection_pkl(pkl), ids, width, height)
        what = "the mask polygons, the fingers (output/tag_detection.pkl) and the features fixed to the camera"
    else:
        what = ("the mask polygons and the features fixed to the camera; the fingers are not masked where they "
                "move (run 'agrumi segment' first)")
    m |= static_features(_spread_frames(session.path(cfg.onboard.video)), m)
    return m, what


def imu_offset(session: Session) -> tuple[float, str]:
    """o_imu (IMU time - session time) for ORB-SLAM3's IMU: agrumi's own estimate
    from ``agrumi track`` when its record is current, else the session.yaml prior."""
    from .track import recorded_offsets

    rec = recorded_offsets(session)
    if rec is not None:
        return float(rec[0]["imu"]["time_offset_s"]), "agrumi track (output/time_offsets.json)"
    return float(session.config.onboard.imu.time_offset_s), "session.yaml onboard.imu.time_offset_s (run 'agrumi track' first for agrumi's estimate)"


def _imu_rows(session: Session, offset: float) -> np.ndarray:
    from .track import load_imu

    imu = load_imu(session, 0.1)
    return np.column_stack([imu.t - offset, imu.gyro, imu.accel])


def run_slam(session_path: str | Path, mode: str = "mono-inertial", vocabulary: str | Path | None = None,
             features: int = DEFAULT_FEATURES, map_first: bool = True, pace: float = DEFAULT_PACE,
             map_backwards: bool | None = None, progress: ProgressFn = no_progress) -> SlamResult:
    """ORB-SLAM3 over the session's on-board video, into ``output/slam-MODE/``:
    UMI's ``camera_trajectory.csv`` (from the second lap over the video, or
    the only one with ``map_first`` False), ``slam_frames.csv`` (per frame: state,
    map, points, time) and ``slam.json`` (the settings used, per pass the
    tracked fraction, the map resets, the time per frame, and any crash).
    ``pace``: frames are fed no faster than ``pace`` x the video's frame
    period (1: real time, what ORB-SLAM3 is built for on a machine with cores
    to spare; 0: as fast as it goes; ``DEFAULT_PACE`` says why 3).
    ``map_backwards``: the mapping lap plays the video backwards; None, the
    default, is ``MAP_BACKWARDS`` in ``mono`` (it says why) and never with an IMU."""
    from .video import VideoReader

    if mode not in MODES:
        raise InputError(f"--mode: '{mode}' is not one of {', '.join(MODES)}")
    if pace < 0:
        raise InputError(f"--pace must be at least 0, got {pace}")
    if features < 100:
        raise InputError(f"--features must be at least 100, got {features}")
    try:
        import pyorbslam3  # noqa: F401  (only to say clearly that the extra is missing)
    except ImportError:
        raise InputError("agrumi slam needs ORB-SLAM3's Python bindings (GPL-3.0): pip install 'agrumi[slam]'") from None
    session = load_session(session_path)
    out = session.output / output_folder(mode)
    io.check_can_write(out, "output", folder=True)
    cfg = session.config.onboard
    video = session.path(cfg.video)
    with VideoReader(video) as r:
        width, height, fps, n = r.width, r.height, r.fps, r.n_frames
    cam = session.onboard_camera(width, height)
    t_frames = np.arange(n) / fps
    inertial = mode == "mono-inertial"
    if map_backwards and inertial:
        raise InputError("the mapping lap plays backwards only in mono: with an IMU, time reversed is not what it measured")
    result = SlamResult(mode)
    offset, offset_source = imu_offset(session)
    imu = _imu_rows(session, offset) if inertial else None
    if inertial and (imu[0, 0] > t_frames[0] + 1.0 or imu[-1, 0] < t_frames[-1] - 1.0):
        raise InputError(f"{session.path(cfg.imu.path)}: the IMU covers {imu[0, 0]:.2f}-{imu[-1, 0]:.2f} s of session time, "
                         f"expected the video's 0-{t_frames[-1]:.2f} s")
    voc, voc_info = resolve_vocabulary(session, vocabulary, progress)
    if voc_info.get("trained_on_this_session"):
        result.warnings.append("the vocabulary was trained on this session's own video: ORB-SLAM3's place recognition "
                               "is optimistic here (give --vocabulary, or train one on other sessions)")
    mask, mask_source = slam_mask(session, width, height)
    if "not masked" in mask_source:
        result.warnings.append(f"{mask_source}: ORB-SLAM3 may track them and read the camera as still")
    if height < UMI_SLAM_SIZE[1]:
        result.warnings.append(f"{video}: {width}x{height}, smaller than the {UMI_SLAM_SIZE[0]}x{UMI_SLAM_SIZE[1]} UMI runs "
                               "ORB-SLAM3 at: monocular maps this small came out wrong on simulated sessions that "
                               "track to a few millimetres at that size (docs/benchmarks.md); read its "
                               "figures with care")
    noise = cfg.imu.noise
    T_imu_cam = cfg.imu.T_imu_cam.as_matrix()
    with tempfile.TemporaryDirectory(prefix="agrumi-slam-") as work:
        work = Path(work)

        settings = work / "orbslam3.yaml"
        io.write_orbslam_settings(settings, width=width, height=height, fps=fps, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
                                  k=tuple(cam.k), T_imu_cam=T_imu_cam, gyro_noise=noise.gyro_noise_density,
                                  accel_noise=noise.accel_noise_density, gyro_walk=noise.gyro_random_walk,
                                  accel_walk=noise.accel_random_walk, imu_rate_hz=cfg.imu.rate_hz, n_features=features)
        names = ("map", "localize") if map_first else ("track",)
        crash = os.environ.get(CRASH_ENV)
        job = SlamJob(str(video.resolve()), str(settings), str(voc), str(work), str(work / "orbslam3.log"), "trajectory.txt",
                      inertial, t_frames, len(names), imu, T_imu_cam, mask, int(crash) if crash else None,
                      pace / fps if pace > 0 else 0.0, map_backwards=bool(MAP_BACKWARDS if map_backwards is None else map_backwards) and not inertial)
        laps, info = run_laps(job, names, progress)
        passes = dict(zip(names, laps))
        if info.get("save_failed"):
            result.warnings.append(f"{info['save_failed']}: the poses are those of tracking time")
        final_name = list(passes)[-1]  # the lap the child reached
        if final_name == "localize" and passes["localize"].error and passes["map"].error is None:
            # the mapping lap is whole: it is ORB-SLAM3's trajectory in one pass, kept rather than lost
            result.warnings.append(f"{passes['localize'].error}; the trajectory is the mapping lap's")
            final_name = "map"
        final = passes[final_name]
        log = work / "orbslam3.log"
        logs = {"orbslam3.log": log.read_text(errors="replace")} if log.is_file() else {}
        for p in passes.values():
            if p.error:
                p.error = p.error.replace(str(log), str(out / "orbslam3.log"))
        result.passes = {name: {**pass_summary(p), "poses_from": "saved trajectory" if info.get("saved_poses", [0] * len(names))[k] else "tracking"}
                         for k, (name, p) in enumerate(passes.items())}
        result.tracked_fraction = result.passes[final_name]["tracked_fraction"]
        result.map_resets = result.passes[final_name]["map_resets"]
        result.ms_per_frame = result.passes[final_name]["ms_per_frame_median"]
        meta = {"mode": mode, "map_first": map_first, "map_lap": ("backwards" if job.backwards(0) else "forwards") if map_first else None,
                "pace": pace, "trajectory_from": final_name, "features": features,
                "vocabulary": voc_info, "imu_time_offset_s": offset if inertial else None,
                "imu_time_offset_source": offset_source if inertial else None, "mask_polygons": len(cfg.mask_polygons), "mask": mask_source, "masked_fraction": float(mask.mean()),
                "video": str(video), "fps": fps, "frames": n, "passes": result.passes,
                "orbslam3_log": log_events(logs.get("orbslam3.log", "")), "warnings": result.warnings,
                "world_frame": "ORB-SLAM3's: the first keyframe of each map (gravity-aligned once the IMU is initialised); "
                               "align it to compare (agrumi evaluate does, per task)"}
        crashed = [p for name, p in passes.items() if p.error and (name == final_name or name == "map")]
        with io.staged_outputs(session.output, output_folder(mode), owned=(output_folder(mode),)) as stage:
            d = stage / output_folder(mode)
            d.mkdir()
            paths = [d / name for name in OUTPUTS]
            write_pass(paths[0], paths[1], t_frames, final)
            io.write_json(paths[2], meta)
            for name, text in logs.items():
                io.write_text(d / name, text)
                paths.append(d / name)
        result.outputs = io.final_paths(stage, session.output, paths)
    if crashed:
        e = crashed[0]
        raise SlamError(f"{e.error}; the {final.done} frames it reported are in "
                        f"{out / 'camera_trajectory.csv'} ({final.tracked.sum()} tracked)")
    return result


def pass_summary(p: PassResult) -> dict:
    n = len(p.state)
    maps = map_indices(p.state)
    ms = p.ms[np.isfinite(p.ms)]
    return {"frames": n, "frames_reported": p.done, "tracked": int(p.tracked.sum()),
            "tracked_fraction": float(p.tracked.sum() / n) if n else 0.0, "maps": int(maps.max() + 1) if n else 0,
            "map_resets": int(maps.max()) if n else 0, "ms_per_frame_median": float(np.median(ms)) if len(ms) else float("nan"),
            "ms_per_frame_p90": float(np.percentile(ms, 90)) if len(ms) else float("nan"), "error": p.error,
            **imu_summary(p.imu_init)}


def imu_summary(imu_init: np.ndarray | None) -> dict:
    """How often, and for how much of a lap, the map tracked in had its IMU
    initialised (None without an IMU). Several initialisations mean ORB-SLAM3
    initialised the IMU, then reset that map and began again."""
    if imu_init is None:
        return {"imu_initializations": None, "imu_initialized_fraction": None}
    on = np.asarray(imu_init, bool)
    rises = int(on[0]) + int(np.count_nonzero(on[1:] & ~on[:-1])) if len(on) else 0
    return {"imu_initializations": rises, "imu_initialized_fraction": float(on.mean()) if len(on) else 0.0}


#: ORB-SLAM3's log lines that say why a map ended (its Tracking.cc and
#: LocalMapping.cc), and how far its inertial initialisation went, counted
#: over the whole run (both laps). A mono-inertial map is fragile until its
#: second visual-inertial BA, which LocalMapping runs once 15 s of keyframes
#: with the camera moving over 5 cm have passed since the IMU's initialisation
#: (the first BA at 5 s)
LOG_EVENTS = {
    # tracking lost while the IMU was not initialised, or before that second BA: the map is reset
    "lost_before_inertial_ba2": "IMU is not or recently initialized. Reseting active map",
    # IMU initialised, then, before that second BA and within 10 s, two keyframe
    # steps added up to under 2 cm (LocalMapping::Run): the map is reset
    "not_enough_motion_after_imu_init": "Not enough motion for initializing. Reseting",
    "bad_imu_reset": "Reset map because local mapper set the bad imu flag",
    "inertial_ba1": "start VIBA 1",
    "inertial_ba2": "start VIBA 2",
    "lost_local_map": "Fail to track local map!",
    "new_map": "Creation of new map with id",
}


def log_events(text: str) -> dict[str, int]:
    """How many times each of ``LOG_EVENTS`` appears in ORB-SLAM3's log."""
    return {k: text.count(v) for k, v in LOG_EVENTS.items()}


def write_pass(traj_path: Path, frames_path: Path, t_frames: np.ndarray, p: PassResult) -> None:
    from scipy.spatial.transform import Rotation

    ok = p.tracked
    xyz = np.where(ok[:, None], p.T_wc[:, :3, 3], 0.0)
    q = np.zeros((len(ok), 4))
    if ok.any():
        q[ok] = Rotation.from_matrix(p.T_wc[ok, :3, :3]).as_quat()
    io.write_umi_camera_trajectory(traj_path, t_frames, xyz, q, ~ok, state=np.where(ok, p.state, np.maximum(p.state, 1)))
    io.write_slam_frames(frames_path, t_frames, p.state, ok, map_indices(p.state), p.n_points, np.nan_to_num(p.ms, nan=-1.0),
                         p.imu_init)
