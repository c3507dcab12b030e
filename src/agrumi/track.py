"""``agrumi track``: the on-board camera's trajectory on the session clock, from
the IMU and the external cameras' marker poses (``fusion`` does the math).

Clocks (docs/conventions.md): the session clock is the on-board video's. The
IMU's offset to it can only be seen in the on-board video itself, so it is
refined from the storage marker's rotation in the on-board camera
(``output/tag_detection.pkl`` from ``agrumi segment``) against the gyro. Each
external camera's clock offset then comes from its marker poses' rotation
against the gyro, now on the session clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from . import formats
from .config import Session, load_session
from .errors import InputError
from .fusion import (
    FusionOptions,
    ImuSamples,
    NoiseModel,
    PoseMeasurements,
    body_rates,
    check_imu,
    estimate_time_offset,
    fuse,
    interpolate_markers,
    storage_clock_offset,
)
from .progress import ProgressFn, no_progress
from .video import VideoReader

METHODS = ("smoother", "eskf", "markers")
#: rates from rotations this long apart average the pose noise down (s)
RATE_WINDOW_S = 0.1
#: an IMU offset estimate worse than this is not trusted over session.yaml's (s)
MAX_IMU_OFFSET_STD_S = 0.01
#: frames with two or more body markers a camera needs for its clock offset
MIN_RATE_FRAMES = 40


@dataclass
class TrackResult:
    method: str
    t: np.ndarray
    T_world_cam: np.ndarray  # (K,4,4)
    pos_std: np.ndarray
    rot_std_deg: np.ndarray
    since_update: np.ndarray
    lost: np.ndarray
    offsets: dict
    gravity: np.ndarray | None = None
    accepted: int = 0
    rejected: int = 0
    outputs: list[Path] = field(default_factory=list)


def load_imu(session: Session, max_gap_s: float) -> ImuSamples:
    """The on-board IMU on its own clock, the accelerometer resampled at the gyro's instants."""
    imu_cfg = session.config.onboard.imu
    if imu_cfg.source != "json":
        raise InputError(f"{session.root / 'session.yaml'}: onboard.imu.source '{imu_cfg.source}' is not readable yet; "
                         "expected 'json' (an imu_data.json)")
    path = session.path(imu_cfg.path)
    data = formats.read_imu_json(path)
    g, a = data.gyro, data.accel
    for name, s in (("GYRO", g), ("ACCL", a)):
        check_imu(ImuSamples(s.t_s, s.values, s.values), max_gap_s, f"{path}: {name}")
    acc = np.stack([np.interp(g.t_s, a.t_s, a.values[:, j]) for j in range(3)], axis=1)
    return ImuSamples(g.t_s, g.values, acc)


def camera_poses(marker_poses: dict, cam: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A camera's usable poses: times (its clock), positions, rotations,
    covariances, marker counts. Frames without a pose, or whose single marker
    is ambiguous, are left out."""
    d = marker_poses[cam]
    ok = (d["n_markers"] >= 1) & ~d["ambiguous"] & np.isfinite(d["x"])
    R = Rotation.from_quat(np.stack([d["qx"], d["qy"], d["qz"], d["qw"]], axis=1)[ok]).as_matrix()
    p = np.stack([d["x"], d["y"], d["z"]], axis=1)[ok]
    return d["t"][ok], p, R, d["cov"][ok], d["n_markers"][ok]


def _rate_lag(t: np.ndarray) -> tuple[int, float]:
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    return max(1, int(round(RATE_WINDOW_S / dt))), dt


def storage_views(session: Session) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The storage marker in the on-board video (``output/tag_detection.pkl``):
    session times, the camera's rotation in the marker's frame, and the marker's
    position in the camera's frame."""
    path = session.output / "tag_detection.pkl"
    if not path.is_file():
        return None
    sid = session.config.storage_marker.id
    t, R, x = [], [], []
    for f in formats.read_tag_detection_pkl(path):
        tag = f["tag_dict"].get(sid)
        if tag is not None:
            t.append(float(f["time"]))
            R.append(cv2.Rodrigues(np.asarray(tag["rvec"], float).reshape(3))[0].T)
            x.append(np.asarray(tag["tvec"], float).reshape(3))
    return np.asarray(t), np.asarray(R).reshape(-1, 3, 3), np.asarray(x).reshape(-1, 3)


def _combine(estimates: list[tuple[float, float, str]]) -> tuple[float, float, str]:
    w = np.array([1 / s ** 2 for _, s, _ in estimates])
    o = float(np.sum(w * [e[0] for e in estimates]) / w.sum())
    return o, float(1 / np.sqrt(w.sum())), "; ".join(f"{how}: {e * 1e3:.1f} +- {sd * 1e3:.1f} ms" for e, sd, how in estimates)


def estimate_offsets(session: Session, imu: ImuSamples, marker_poses: dict, R_imu_cam: np.ndarray,
                     span_s: float = 10.0) -> tuple[dict, ImuSamples]:
    """All clock offsets, and the IMU moved onto the session clock.

    Each external camera's rotation against the gyro gives its clock relative
    to the IMU's (d = o_cam + o_imu) precisely. The IMU's own offset needs the
    on-board video, which holds the session clock: the storage marker's
    rotation against the gyro gives it directly, and for each camera that sees
    the gripper while the on-board camera sees the storage marker, the
    marker's fixed place gives o_cam, so o_imu = d - o_cam. These are combined
    by their inverse variances; with none, session.yaml's value stands."""
    nominal = session.config.onboard.imu.time_offset_s
    R_ic = R_imu_cam[:3, :3]
    rel, dropped = {}, {}
    for cam in sorted(marker_poses):
        t, _, R, _, n = camera_poses(marker_poses, cam)
        multi = n >= 2  # single-marker rotations are too noisy for rates
        if multi.sum() < MIN_RATE_FRAMES:
            # too few views to time this camera: its poses are left out, not trusted at a guessed time
            dropped[cam] = (f"only {int(multi.sum())} frames with two or more body markers; {MIN_RATE_FRAMES} are "
                            "needed to find its clock offset, so its poses are not used")
            continue
        lag, dt = _rate_lag(t[multi])
        ta, tb, w = body_rates(t[multi], R[multi], 1.5 * dt, lag)
        rel[cam] = estimate_time_offset(imu.t, imu.gyro, ta, tb, w @ R_ic.T, span_s=span_s)  # IMU time - camera time
    sources = []
    views = storage_views(session)
    if views is not None and len(views[0]) >= 40:
        ts, R_sc, x_cs = views
        lag, dt = _rate_lag(ts)
        ta, tb, w = body_rates(ts, R_sc, 1.5 * dt, lag)
        e = estimate_time_offset(imu.t, imu.gyro, ta, tb, w @ R_ic.T)
        if e.std_s < MAX_IMU_OFFSET_STD_S:
            sources.append((e.offset_s, e.std_s, "storage marker rotation vs gyro"))
        for cam, d in rel.items():
            t, p, R, _, n = camera_poses(marker_poses, cam)
            m = n >= 2
            # o_cam is near d - nominal: search +-0.2 s around it
            c = d.offset_s - nominal
            oc = storage_clock_offset(ts, x_cs, t[m], p[m], R[m], (c - 0.2, c + 0.2))
            if oc is not None and oc.std_s < MAX_IMU_OFFSET_STD_S:
                sources.append((d.offset_s - oc.offset_s, float(np.hypot(d.std_s, oc.std_s)), f"storage marker's place seen by {cam}"))
    if sources:
        o_imu, std, how = _combine(sources)
    else:
        o_imu, std, how = nominal, None, "session.yaml's value (no usable storage-marker views: run 'agrumi segment' first)"
    offsets = {"imu": {"time_offset_s": o_imu, "std_s": std, "nominal_s": nominal, "method": how}, "cameras": {}}
    if not rel:
        raise InputError(f"{session.output / 'marker_poses.csv'}: no camera can be timed against the IMU: "
                         + "; ".join(f"{c}: {why}" for c, why in dropped.items()))
    for cam, why in dropped.items():
        offsets["cameras"][cam] = {"clock_offset_s": None, "std_s": None, "dropped": why}
    for cam, d in rel.items():
        sd = float(np.hypot(d.std_s, std)) if std is not None else None
        offsets["cameras"][cam] = {"clock_offset_s": d.offset_s - o_imu, "std_s": sd, "relative_to_imu_s": d.offset_s,
                                   "relative_std_s": d.std_s, "n_rates": d.n, "rms_rad_s": d.rms_rad_s}
    return offsets, ImuSamples(imu.t - o_imu, imu.gyro, imu.accel)


def measurements(marker_poses: dict, offsets: dict) -> PoseMeasurements:
    """Every camera's poses on the session clock, in time order."""
    parts = []
    for k, cam in enumerate(sorted(marker_poses)):
        if offsets["cameras"].get(cam, {}).get("clock_offset_s") is None:
            continue  # a camera that could not be timed
        t, p, R, cov, _ = camera_poses(marker_poses, cam)
        parts.append((t + offsets["cameras"][cam]["clock_offset_s"], p, R, cov, np.full(len(t), k)))
    t = np.concatenate([x[0] for x in parts])
    o = np.argsort(t, kind="stable")
    return PoseMeasurements(t[o], *(np.concatenate([x[i] for x in parts])[o] for i in range(1, 5)))


def run_track(session_path: str | Path, method: str = "smoother", progress: ProgressFn = no_progress,
              max_imu_gap_s: float = 0.1) -> TrackResult:
    """Fuse, write the trajectory files to ``output/``, and return them."""
    if method not in METHODS:
        raise InputError(f"--method: '{method}' is not one of {', '.join(METHODS)}")
    session = load_session(session_path)
    out = session.output
    mp_path = out / "marker_poses.csv"
    if not mp_path.is_file():
        raise InputError(f"{mp_path}: no marker poses (run 'agrumi localize {session.root}' first)")
    progress("track", 0, 3)
    imu_cfg = session.config.onboard.imu
    T_ic = imu_cfg.T_imu_cam.as_matrix()
    imu = load_imu(session, max_imu_gap_s)
    marker_poses = formats.read_marker_poses(mp_path)
    offsets, imu_s = estimate_offsets(session, imu, marker_poses, T_ic)
    meas = measurements(marker_poses, offsets)
    progress("track", 1, 3)
    with VideoReader(session.path(session.config.onboard.video)) as r:
        n_frames, fps = len(r.index().pts), r.fps
    t = np.arange(n_frames) / fps
    nz = imu_cfg.noise
    noise = NoiseModel(nz.gyro_noise_density, nz.accel_noise_density, nz.gyro_random_walk, nz.accel_random_walk)
    T = np.tile(np.eye(4), (n_frames, 1, 1))
    if method == "markers":
        T[:, :3, 3], T[:, :3, :3], near = interpolate_markers(meas, t)
        res = TrackResult(method, t, T, np.full(n_frames, np.nan), np.full(n_frames, np.nan), near, np.zeros(0, bool), offsets)
    else:
        f = fuse(imu_s, meas, t, T_ic, noise, FusionOptions(smooth=method == "smoother"))
        T[:, :3, 3], T[:, :3, :3] = f.p, f.R
        res = TrackResult(method, t, T, f.pos_std, f.rot_std_deg, f.since_update, np.zeros(0, bool), offsets,
                          f.gravity, f.accepted, f.rejected)
        offsets["gravity_world_m_s2"] = f.gravity.tolist()
        offsets["gravity_std_m_s2"] = f.gravity_std.tolist()
    # outside the span of the marker poses nothing measured the pose: UMI's "lost"
    res.lost = (t < meas.t[0]) | (t > meas.t[-1])
    progress("track", 2, 3)
    res.outputs = write_track_outputs(out, res, np.asarray(session.config.gripper.tcp_offset_m, float))
    progress("track", 3, 3)
    return res


def write_track_outputs(out: Path, res: TrackResult, tcp_offset: np.ndarray) -> list[Path]:
    p, R = res.T_world_cam[:, :3, 3], res.T_world_cam[:, :3, :3]
    q = Rotation.from_matrix(R).as_quat()
    q[q[:, 3] < 0] *= -1
    header = f"agrumi track --method {res.method}: on-board camera in the world frame, session clock"
    paths = [out / "trajectory.tum", out / "tcp_trajectory.tum", out / "camera_trajectory.csv",
             out / "trajectory_quality.csv", out / "time_offsets.json"]
    formats.write_tum(paths[0], res.t, p, q, header)
    formats.write_tum(paths[1], res.t, p + np.einsum("nij,j->ni", R, tcp_offset), q,
                      header.replace("on-board camera", "TCP (camera frame moved by gripper.tcp_offset_m)"))
    formats.write_umi_camera_trajectory(paths[2], res.t, p, q, res.lost)
    formats.write_csv(paths[3], ["t", "pos_std_m", "rot_std_deg", "since_update_s"],
                      np.column_stack([res.t, res.pos_std, res.rot_std_deg, res.since_update]))
    formats.write_json(paths[4], {"method": res.method, **res.offsets})
    return paths
