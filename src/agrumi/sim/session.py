"""``simulate``: write a complete session folder with its ground truth.

The session is read by the pipeline exactly as a real one is. Rendering runs
frame-parallel on every core (spawned workers, each frame seeded by its index,
so the output does not depend on the number of workers).
"""

from __future__ import annotations

import datetime as dt
import multiprocessing as mp
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import __version__, io
from ..camera import UMI_GOPRO_2_7K
from ..config import ImuNoise, Transform, validate_config
from ..errors import AgrumiError, InputError
from ..geometry import invert
from ..imu import GRAVITY_M_S2, UMI_GOPRO_T_IMU_CAM
from ..progress import ProgressFn, no_progress
from ..video import VideoWriter
from . import scene as sc
from .external import ExternalRenderer
from .imu_synth import synthesize_imu
from .motion import (
    LEAVE_DISTANCE,
    MAX_FRUIT_SIZE,
    Motion,
    calibration_motion,
    generate_motion,
)
from .onboard import OnboardRenderer
from .presets import PRESETS, Preset, get_preset
from .wind import gripper_points, wind_leaves

_RENDERERS: dict = {}  # what the workers render from


def _init_worker(renderers: dict) -> None:
    global _RENDERERS
    _RENDERERS = renderers
    cv2.setNumThreads(1)  # the workers fill the cores


def _render_one(job: tuple[str, int]) -> np.ndarray:
    name, index = job
    return _RENDERERS[name].render(index)


@dataclass
class VideoJob:
    name: str  # progress label and key
    renderer: object  # has .cam (width, height) and .render(index)
    n_frames: int
    path: Path
    fps: float
    crf: int = 18
    preset: str = "superfast"


def _render_videos(jobs: list[VideoJob], progress: ProgressFn, workers: int) -> None:
    """Render several videos at once: frames of all of them, interleaved in
    proportion to their lengths, go to one pool of spawned workers, and the main
    process encodes each as it arrives (in order per video)."""
    global _RENDERERS
    _RENDERERS = {j.name: j.renderer for j in jobs}
    order = sorted(((i / j.n_frames, k, i) for k, j in enumerate(jobs) for i in range(j.n_frames)))
    tasks = [(jobs[k].name, i) for _, k, i in order]
    writers = {j.name: VideoWriter(j.path, j.renderer.cam.width, j.renderer.cam.height, j.fps, j.crf, j.preset) for j in jobs}
    done = {j.name: 0 for j in jobs}
    total = {j.name: j.n_frames for j in jobs}
    # Spawned workers, each given the renderers once: a fork of a process that
    # has already run other stages (FFmpeg, OpenCV, BLAS, AprilTag threads)
    # crashed now and then in the test suite.
    pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(_RENDERERS,)) if workers > 1 else None
    try:
        frames = pool.imap(_render_one, tasks, chunksize=4) if pool else map(_render_one, tasks)
        for (name, _), frame in zip(tasks, frames):
            writers[name].write(frame)
            done[name] += 1
            progress(name, done[name], total[name])
        for w in writers.values():
            w.close()
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    finally:
        if pool is not None:
            pool.terminate()
        _RENDERERS = {}


@dataclass(frozen=True)
class SimulationResult:
    path: Path
    duration_s: float
    n_tasks: int
    onboard_frames: int
    external_frames: dict[str, int]


def _crossing(t: np.ndarray, f: np.ndarray, start: float, above: bool) -> float:
    """First time >= start where f crosses 0 upwards (above) or downwards."""
    m = t >= start
    tt, ff = t[m], f[m]
    idx = np.nonzero(ff > 0)[0] if above else np.nonzero(ff < 0)[0]
    if len(idx) == 0:
        return float("nan")
    i = idx[0]
    if i == 0:
        return float(tt[0])
    return float(tt[i - 1] + (tt[i] - tt[i - 1]) * ff[i - 1] / (ff[i - 1] - ff[i]))


def ground_truth_events(motion: Motion, scene: sc.Scene, fps: float) -> list[dict]:
    """Task boundaries as the paper defines them, from the true signals."""
    t = np.arange(0.0, motion.duration, 1e-3)
    w = motion.width(t)
    p, _ = motion.camera_pose(t)
    dist = np.linalg.norm(p - scene.T_S_storage[:3, 3], axis=1)
    tasks, start = [], 0.0
    for task in motion.tasks:
        grasp = _crossing(t, w - MAX_FRUIT_SIZE, start, above=False)
        release = _crossing(t, w - MAX_FRUIT_SIZE, grasp, above=True)
        end = _crossing(t, dist - LEAVE_DISTANCE, release, above=True)
        a = scene.apples[task.apple]
        tasks.append(
            {
                "index": task.index,
                "start_time": start,
                "grasp_time": grasp,
                "release_time": release,
                "end_time": end,
                "start_frame": int(np.ceil(start * fps - 1e-9)),
                "end_frame": int(np.ceil(end * fps - 1e-9)),
                "contact_time": task.contact_time,
                "open_time": task.open_time,
                "apple_diameter_m": 2 * a.radius,
                "twist_angle_deg": task.twist_angle_deg,
                "twist_peak_rad_s": task.twist_peak_rad_s,
            }
        )
        start = end
    return tasks


def simulate(
    out_dir: str | Path,
    preset: str | Preset = "quick",
    seed: int = 0,
    n_tasks: int | None = None,
    n_external: int | None = None,
    finger_dropout: float | None = None,
    storage_occluded: bool | None = None,
    wind: float | None = None,
    repeating_foliage: bool | None = None,
    onboard_size: tuple[int, int] | None = None,
    onboard_only: bool | None = None,
    overwrite: bool = False,
    workers: int | None = None,
    progress: ProgressFn = no_progress,
) -> SimulationResult:
    """Render a session into ``out_dir`` (written to a temporary folder beside it,
    renamed at the end). The same arguments give the same files.

    ``wind`` (m/s, 0 to 15) hangs a layer of leaves in front of the wall that
    sway in it (wind.py); ``repeating_foliage`` repeats one 0.5 m tile over the
    wall. Neither touches the ground truth, and neither changes anything else
    the seed draws (layout, apples, motion, light, clocks). ``onboard_size``
    (width, height) renders the on-board videos at another size than the
    preset's, the same lens scaled: the quick preset's 480x360 is too small
    for ORB-SLAM3, which UMI runs at 960x720 (docs/benchmarks.md).
    ``onboard_only``: no external camera recorded (Preset.onboard_only), the
    same session otherwise."""
    if isinstance(preset, Preset):
        p = preset
    else:
        p = get_preset(preset, n_tasks, n_external, finger_dropout, storage_occluded, wind, repeating_foliage,
                       onboard_size, onboard_only)
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise InputError(f"{out}: already exists and is not empty (pass --overwrite to replace it)")
    workers = workers or len(os.sched_getaffinity(0))
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        result = _write_session(tmp, p, seed, workers, progress)
        _write_manifest(tmp, p, seed, result)
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            out.rename(trash)
            tmp.rename(out)
            shutil.rmtree(trash)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return SimulationResult(out, result.duration_s, result.n_tasks, result.onboard_frames, result.external_frames)


#: what simulate made a session with (its preset, seed and agrumi version) and
#: the sha256 of every file it wrote: with it ``agrumi demo`` can tell an
#: untouched session made with the same arguments, and reuse it instead of
#: rendering it again. Deterministic (no paths, no times), as the rest is.
MANIFEST = "groundtruth/simulation.json"


def _session_files(root: Path) -> list[Path]:
    """Every file of the session simulate wrote: all but the pipeline's output/
    and the manifest, through linked folders too (a user may link the videos in)."""
    files = []
    for d, dirs, names in os.walk(root, followlinks=True):
        if Path(d) == root:
            dirs[:] = [n for n in dirs if n != "output"]
        files += [Path(d) / n for n in names]
    return sorted(f for f in files if f.relative_to(root).as_posix() != MANIFEST)


def _made_with_parameters(p: Preset, seed: int) -> dict:
    import dataclasses
    import json

    return json.loads(json.dumps({"preset": dataclasses.asdict(p), "seed": seed}))


def _write_manifest(root: Path, p: Preset, seed: int, result: SimulationResult) -> None:
    io.write_json(root / MANIFEST, {
        "agrumi_version": __version__,
        "parameters": _made_with_parameters(p, seed),
        "result": {"duration_s": result.duration_s, "n_tasks": result.n_tasks, "onboard_frames": result.onboard_frames,
                   "external_frames": result.external_frames},
        "files": {f.relative_to(root).as_posix(): io.sha256_file(f) for f in _session_files(root)},
    })


def reusable_session(out_dir: str | Path, preset: str | Preset, seed: int, **options) -> SimulationResult | None:
    """The session in ``out_dir`` when simulate would write the same one now:
    its manifest names the same preset (``options`` as simulate takes them),
    seed and agrumi version, and every file it lists is there, unchanged, with
    no other. None otherwise, or when the manifest cannot be read."""
    out = Path(out_dir)
    p = preset if isinstance(preset, Preset) else get_preset(preset, **options)
    try:
        m = io.read_json(out / MANIFEST)
        if (m["agrumi_version"] != __version__ or m["parameters"] != _made_with_parameters(p, seed)):
            return None
        files = {f.relative_to(out).as_posix(): f for f in _session_files(out)}
        if set(files) != set(m["files"]) or any(io.sha256_file(f) != m["files"][k] for k, f in files.items()):
            return None
        r = m["result"]
        return SimulationResult(out, float(r["duration_s"]), int(r["n_tasks"]), int(r["onboard_frames"]),
                                {str(k): int(v) for k, v in r["external_frames"].items()})
    except (AgrumiError, OSError, KeyError, TypeError, ValueError, AttributeError):
        return None  # no manifest, or not one we wrote: render again


def _T(T: np.ndarray) -> dict:
    return Transform.from_matrix(T).model_dump(exclude_none=True)


#: each external camera's clock offset (session time of its first frame) is drawn in this range (s)
CLOCK_OFFSET_S = (-5.0, 5.0)


@dataclass(frozen=True)
class Lighting:
    """A session's light: ``gain`` scales the scene's brightness (overcast to
    bright sun), ``haze`` (0-1) lifts the blacks towards a grey veil (haze,
    flare), lowering the contrast; each external camera adds its own gain."""

    gain: float = 1.0
    haze: float = 0.0
    camera_gain: tuple[float, ...] = ()

    def apply(self, img: np.ndarray, gain: float = 1.0, power: float = 1.0) -> np.ndarray:
        """In place on a float32 RGB image; returns it. ``power`` < 1: an auto
        exposure that takes out part of the session's gain."""
        g = np.float32(self.gain**power * gain)
        img *= g * np.float32(1.0 - self.haze)
        img += g * np.float32(self.haze * 110.0)
        return img


def draw_lighting(rng: np.random.Generator, n_external: int) -> Lighting:
    # log-uniform 0.55-1.5: an overcast morning to noon sun; a camera's auto
    # exposure takes out some of it (onboard.py, external.py)
    return Lighting(float(np.exp(rng.uniform(np.log(0.55), np.log(1.5)))), float(rng.uniform(0.0, 0.35)),
                    tuple(float(g) for g in rng.uniform(0.85, 1.15, n_external)))


def draw_timing(rng: np.random.Generator, names: list[str]) -> tuple[dict[str, float], dict[str, float], float]:
    """Each external camera's clock offset (session time of its first frame) and
    how long it records past the on-board video's end, and the hold the picker
    must keep at the start. The cameras are started by hand before or after the
    on-board one: one that starts late must still see the whole harvest, so the
    picker holds still until the last one runs (and 0.3-0.6 s more)."""
    offsets = {n: float(rng.uniform(*CLOCK_OFFSET_S)) for n in names}
    tails = {n: float(rng.uniform(0.3, 1.0)) for n in names}
    lead = max(0.0, max(offsets.values())) + float(rng.uniform(0.3, 0.6))
    return offsets, tails, lead


def external_frame_count(duration_s: float, clock_offset_s: float, tail_s: float, fps: float) -> int:
    """Frames of an external camera whose first frame is at session time
    ``clock_offset_s`` and whose last is ``tail_s`` or less past ``duration_s``."""
    return int(np.floor((duration_s + tail_s - clock_offset_s) * fps)) + 1


def made_with(p: Preset, seed: int, scene: sc.Scene | None = None) -> str:
    """How a session was made, for its session.yaml's first line: the preset
    and seed, and the scene options when they are on (``--wind``,
    ``--repeating-foliage``, ``--onboard-size`` other than the preset's;
    nothing more when off, as before them)."""
    made = f"preset {p.name}, seed {seed}"
    if p.wind > 0:
        leaves = getattr(scene, "leaves", None)
        made += f", wind {p.wind:g} m/s" + (f" ({leaves.n_leaves} leaves swaying in front of the trees)" if leaves is not None else "")
    if p.repeating_foliage:
        made += f", repeating foliage (a {sc.FOLIAGE_TILE_M:g} m tile)"
    if p.name in PRESETS and p.onboard_size != PRESETS[p.name].onboard_size:
        made += f", on board {p.onboard_size[0]}x{p.onboard_size[1]}"
    if p.onboard_only:
        made += ", on board only (no external camera)"
    return made


def _write_session(root: Path, p: Preset, seed: int, workers: int, progress: ProgressFn) -> SimulationResult:
    rng = np.random.default_rng(seed)
    scene = sc.build_scene(rng, p.n_tasks, p.external_size, p.n_external, p.external_distance_m, p.repeating_foliage)
    clock_offsets, tails, lead = draw_timing(rng, [r.name for r in scene.rigs])
    motion = generate_motion(rng, scene, p, lead_s=lead)
    if p.wind > 0:
        # own generator: the wind changes nothing else the seed draws
        t = np.arange(0.0, motion.duration, 1 / 30)
        pc, Rc = motion.camera_pose(t)
        scene.leaves = wind_leaves(np.random.default_rng([seed, 1900]), scene, p.wind, gripper_points(pc, Rc), pc)
    lighting = draw_lighting(rng, len(scene.rigs))
    T_W_S = invert(scene.T_S_W)
    noise = ImuNoise()
    imu, imu_truth = synthesize_imu(rng, motion, UMI_GOPRO_T_IMU_CAM, noise)
    start_date = dt.datetime(2026, 6, 1, 9, 0, 0, tzinfo=dt.timezone.utc) + dt.timedelta(seconds=int(rng.integers(0, 8 * 3600)))
    blackouts = []
    if p.blackout_period_s > 0:
        t0 = p.blackout_period_s - p.blackout_s
        while t0 < motion.duration:
            blackouts.append((t0, t0 + p.blackout_s))
            t0 += p.blackout_period_s

    for d in ("onboard", "external", "calibration", "groundtruth", "output"):
        if not (d == "external" and p.onboard_only):
            (root / d).mkdir()
    # -- videos -----------------------------------------------------------------------
    w, h = p.onboard_size
    onboard_cam = UMI_GOPRO_2_7K.scaled(w, h)
    n_onboard = int(np.floor(motion.duration * p.onboard_fps)) + 1
    onboard = OnboardRenderer(onboard_cam, scene, motion, p.onboard_fps, seed, p.finger_dropout, p.storage_occluded, lighting)
    jobs = [VideoJob("on-board video", onboard, n_onboard, root / "onboard/video.mp4", p.onboard_fps)]
    cal = calibration_motion(rng, motion)
    cal_renderer = OnboardRenderer(onboard_cam, scene, cal, p.onboard_fps, seed + 1, lighting=lighting)
    n_cal = int(np.floor(cal.duration * p.onboard_fps)) + 1
    jobs.append(VideoJob("gripper calibration", cal_renderer, n_cal, root / "onboard/gripper_calibration.mp4", p.onboard_fps))
    n_ext = {}
    recorded = [] if p.onboard_only else scene.rigs  # the rigs are drawn either way: the seed's scene is the same
    for k, rig in enumerate(recorded):
        r = ExternalRenderer(rig, scene, motion, clock_offsets[rig.name], seed, blackouts, p.external_fps, lighting, lighting.camera_gain[k])
        n_ext[rig.name] = external_frame_count(motion.duration, clock_offsets[rig.name], tails[rig.name], p.external_fps)
        # webcam-like streams: a lighter encoder setting, as such cameras record
        jobs.append(VideoJob(f"{rig.name} video", r, n_ext[rig.name], root / f"external/{rig.name}.mp4", p.external_fps, 20, "ultrafast"))
    _render_videos(jobs, progress, workers)
    # -- sensor data and calibration ---------------------------------------------------
    io.write_imu_json(root / "onboard/imu_data.json", imu, p.onboard_fps, start_date)
    io.write_openicc_intrinsics(root / "calibration/gopro_intrinsics_2_7k.json", UMI_GOPRO_2_7K, 59.94005994005994)
    for rig in recorded:
        io.write_pinhole_intrinsics(root / f"calibration/{rig.name}_intrinsics.json", rig.camera)
    # -- ground truth ------------------------------------------------------------------
    t_frames = np.arange(n_onboard) / p.onboard_fps
    pc, Rc = motion.camera_pose(t_frames)
    T_S_C = np.tile(np.eye(4), (len(t_frames), 1, 1))
    T_S_C[:, :3, :3], T_S_C[:, :3, 3] = Rc, pc
    T_W_C = T_W_S @ T_S_C
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T_W_C[:, :3, :3]).as_quat()
    io.write_tum(root / "groundtruth/trajectory.tum", t_frames, T_W_C[:, :3, 3], q,
                      header="on-board camera pose in the world frame (tag under cam0), session clock\nt x y z qx qy qz qw")
    io.write_csv(root / "groundtruth/gripper_width.csv", ["t", "width_m"], np.column_stack([t_frames, motion.width(t_frames)]))
    events = ground_truth_events(motion, scene, p.onboard_fps)
    io.write_json(root / "groundtruth/events.json", {"fps": p.onboard_fps, "tasks": events,
                                                          "blackouts_s": [list(b) for b in blackouts]})
    if recorded:
        io.write_json(
            root / "groundtruth/rig.json",
            {"cameras": {r.name: {"T_world_cam": T_W_S @ r.T_S_cam, "clock_offset": clock_offsets[r.name]} for r in recorded}},
        )
    io.write_csv(
        root / "groundtruth/imu_biases.csv",
        ["t", "bgx", "bgy", "bgz", "bax", "bay", "baz"],
        np.column_stack([imu_truth.t_session, imu_truth.gyro_bias, imu_truth.accel_bias]),
    )
    io.write_json(
        root / "groundtruth/imu.json",
        {
            "gravity_world_m_s2": T_W_S[:3, :3] @ np.array([0.0, 0.0, -GRAVITY_M_S2]),
            "time_offset_s": imu_truth.time_offset_s,
            "rate_hz": imu_truth.rate_hz,
            "T_imu_cam": UMI_GOPRO_T_IMU_CAM,
            "biases": "imu_biases.csv",
            "T_world_storage": T_W_S @ scene.T_S_storage,
        },
    )
    # -- session.yaml ------------------------------------------------------------------
    cfg = {
        "format_version": 1,
        "name": f"simulated-{p.name}-seed{seed}",
        "task": "harvest the apple and place it in the box",
        "onboard": {
            "video": "onboard/video.mp4",
            "intrinsics": "calibration/gopro_intrinsics_2_7k.json",
            "gripper_calibration": "onboard/gripper_calibration.mp4",
            "imu": {
                "source": "json",
                "path": "onboard/imu_data.json",
                "rate_hz": 200.0,
                "T_imu_cam": {"matrix": UMI_GOPRO_T_IMU_CAM.tolist()},
                "time_offset_s": 0.0,
                "noise": noise.model_dump(),
            },
            "mask_polygons": [[list(xy) for xy in sc.HOUSING_POLYGON]],
        },
        "gripper": {
            "dictionary": sc.ARUCO_DICT,
            "left_finger": {"id": sc.FINGER_IDS[0], "size_m": sc.FINGER_SIZE},
            "right_finger": {"id": sc.FINGER_IDS[1], "size_m": sc.FINGER_SIZE},
            "finger_nominal_depth_m": sc.FINGER_DEPTH,
            "finger_depth_tolerance_m": 0.008,
            "body_markers": [{"id": m.id, "size_m": m.size, "group": m.group, "T_cam_marker": _T(m.T_C_marker)} for m in sc.body_markers()],
            "tcp_offset_m": sc.TCP_OFFSET.tolist(),
        },
        "storage_marker": {"id": sc.STORAGE_ID, "size_m": sc.STORAGE_SIZE},
        "external_cameras": {
            r.name: {
                "video": f"external/{r.name}.mp4",
                "intrinsics": f"calibration/{r.name}_intrinsics.json",
                "tag": {"id": r.tag_id, "size_m": r.tag_size, "T_tag_cam": _T(invert(r.T_cam_tag))},
            }
            for r in recorded
        },
        "thresholds": {
            "max_gripper_width_m": sc.MAX_WIDTH,
            "max_fruit_size_m": MAX_FRUIT_SIZE,
            "storage_leave_distance_m": LEAVE_DISTANCE,
        },
        "groundtruth": {
            "trajectory": "groundtruth/trajectory.tum",
            "events": "groundtruth/events.json",
            **({"rig": "groundtruth/rig.json"} if recorded else {}),
            "gripper_width": "groundtruth/gripper_width.csv",
            "imu": "groundtruth/imu.json",
        },
        "output_dir": "output",
    }
    validate_config(cfg, root, "session.yaml")  # what we write must load
    header = f"# agrumi session, written by agrumi {__version__} simulate ({made_with(p, seed, scene)}).\n# Fields: docs/session-format.md\n"
    io.write_yaml(root / "session.yaml", cfg, header)
    return SimulationResult(root, motion.duration, len(events), n_onboard, n_ext)
