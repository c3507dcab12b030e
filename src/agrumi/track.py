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

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from . import formats
from .config import ImuNoise, Session, load_session
from .errors import InputError
from .fusion import (
    FusionOptions,
    ImuSamples,
    NoiseModel,
    OffsetEstimate,
    PoseMeasurements,
    attitude_time_offset,
    body_rates,
    check_imu,
    estimate_time_offset,
    fuse,
    gyro_attitude,
    interpolate_markers,
    storage_clock_offset,
)
from .fusion_rl import fuse_rl
from .progress import ProgressFn, no_progress
from .video import VideoReader

METHODS = ("smoother", "eskf", "rl", "markers")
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
    gravity: np.ndarray | None = None  # world frame, m/s^2 (not for "markers")
    gravity_std: np.ndarray | None = None
    #: the IMU biases, medians over the session: {"gyro_rad_s": [3], "accel_m_s2": [3]}
    imu_bias: dict | None = None
    accepted: int = 0
    rejected: int = 0
    outputs: list[Path] = field(default_factory=list)
    #: with --refine-rig: {camera: {"T_correction", "rms_before_m", "rms_after_m", "n"}}
    rig_corrections: dict | None = None


@dataclass(frozen=True)
class CameraPoses:
    """One external camera's usable poses of the on-board camera, on its own clock."""

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    cov: np.ndarray
    n_markers: np.ndarray


@dataclass
class TrackInputs:
    """What the fusion reads from a session, read once."""

    session: Session
    imu: ImuSamples  # on the IMU's clock
    cameras: dict[str, CameraPoses]
    T_imu_cam: np.ndarray
    noise: NoiseModel
    frame_times: np.ndarray  # session clock, one per on-board frame


def load_imu(session: Session, max_gap_s: float) -> ImuSamples:
    """The on-board IMU on its own clock, the accelerometer resampled at the gyro's instants."""
    imu_cfg = session.config.onboard.imu
    if imu_cfg.source != "json":
        raise InputError(f"{session.root / 'session.yaml'}: onboard.imu.source '{imu_cfg.source}' is not readable yet; "
                         "expected 'json' (an imu_data.json)")
    return read_imu_any(session.path(imu_cfg.path), max_gap_s)


def camera_poses(marker_poses: dict, cam: str) -> CameraPoses:
    """A camera's usable poses from marker_poses.csv: frames without a pose, or
    whose single marker is ambiguous, are left out."""
    d = marker_poses[cam]
    ok = (d["n_markers"] >= 1) & ~d["ambiguous"] & np.isfinite(d["x"])
    R = Rotation.from_quat(np.stack([d["qx"], d["qy"], d["qz"], d["qw"]], axis=1)[ok]).as_matrix()
    p = np.stack([d["x"], d["y"], d["z"]], axis=1)[ok]
    return CameraPoses(d["t"][ok], p, R, d["cov"][ok], d["n_markers"][ok])


def load_track_inputs(session_path: str | Path, max_imu_gap_s: float = 0.1) -> TrackInputs:
    session = load_session(session_path)
    mp_path = session.output / "marker_poses.csv"
    if not mp_path.is_file():
        raise InputError(f"{mp_path}: no marker poses (run 'agrumi localize {session.root}' first)")
    imu_cfg = session.config.onboard.imu
    marker_poses = formats.read_marker_poses(mp_path)
    with VideoReader(session.path(session.config.onboard.video)) as r:
        frame_times = np.arange(len(r.index().pts)) / r.fps  # packets only, nothing decoded
    nz = imu_cfg.noise
    return TrackInputs(session, load_imu(session, max_imu_gap_s), {c: camera_poses(marker_poses, c) for c in sorted(marker_poses)},
                       imu_cfg.T_imu_cam.as_matrix(),
                       NoiseModel(nz.gyro_noise_density, nz.accel_noise_density, nz.gyro_random_walk, nz.accel_random_walk),
                       frame_times)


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


def estimate_offsets(inputs: TrackInputs, span_s: float = 10.0) -> dict:
    """All clock offsets (the ``time_offsets.json`` layout, gravity aside).

    Each external camera's rotation against the gyro gives its clock relative
    to the IMU's (d = o_cam + o_imu) precisely. The IMU's own offset needs the
    on-board video, which holds the session clock: the storage marker's
    rotation against the gyro gives it directly, and for each camera that sees
    the gripper while the on-board camera sees the storage marker, the
    marker's fixed place gives o_cam, so o_imu = d - o_cam. These are combined
    by their inverse variances; with none, session.yaml's value stands."""
    session, imu = inputs.session, inputs.imu
    nominal = session.config.onboard.imu.time_offset_s
    R_ic = inputs.T_imu_cam[:3, :3]
    rel, dropped, multi = {}, {}, {}
    for cam, c in inputs.cameras.items():
        m = c.n_markers >= 2  # single-marker rotations are too noisy for rates
        if m.sum() < MIN_RATE_FRAMES:
            # too few views to time this camera: its poses are left out, not trusted at a guessed time
            dropped[cam] = (f"only {int(m.sum())} frames with two or more body markers; {MIN_RATE_FRAMES} are "
                            "needed to find its clock offset, so its poses are not used")
            continue
        multi[cam] = m
        lag, dt = _rate_lag(c.t[m])
        ta, tb, w = body_rates(c.t[m], c.R[m], 1.5 * dt, lag)
        rel[cam] = estimate_time_offset(imu.t, imu.gyro, ta, tb, w @ R_ic.T, span_s=span_s)  # IMU time - camera time
    if not rel:
        raise InputError(f"{session.output / 'marker_poses.csv'}: no camera can be timed against the IMU: "
                         + "; ".join(f"{c}: {why}" for c, why in dropped.items()))
    sources = []
    views = storage_views(session)
    if views is not None and len(views[0]) >= MIN_RATE_FRAMES:
        ts, R_sc, x_cs = views
        lag, dt = _rate_lag(ts)
        ta, tb, w = body_rates(ts, R_sc, 1.5 * dt, lag)
        e = estimate_time_offset(imu.t, imu.gyro, ta, tb, w @ R_ic.T)
        if e.std_s < MAX_IMU_OFFSET_STD_S:
            sources.append((e.offset_s, e.std_s, "storage marker rotation vs gyro"))
        for cam, d in rel.items():
            c, m = inputs.cameras[cam], multi[cam]
            guess = d.offset_s - nominal  # o_cam is near this: search +-0.2 s around it
            oc = storage_clock_offset(ts, x_cs, c.t[m], c.p[m], c.R[m], (guess - 0.2, guess + 0.2))
            if oc is not None and oc.std_s < MAX_IMU_OFFSET_STD_S:
                sources.append((d.offset_s - oc.offset_s, float(np.hypot(d.std_s, oc.std_s)), f"storage marker's place seen by {cam}"))
    if sources:
        o_imu, std, how = _combine(sources)
    else:
        o_imu, std, how = nominal, None, "session.yaml's value (no usable storage-marker views: run 'agrumi segment' first)"
    offsets = {"imu": {"time_offset_s": o_imu, "std_s": std, "nominal_s": nominal, "method": how}, "cameras": {}}
    for cam, why in dropped.items():
        offsets["cameras"][cam] = {"clock_offset_s": None, "std_s": None, "dropped": why}
    for cam, d in rel.items():
        sd = float(np.hypot(d.std_s, std)) if std is not None else None
        offsets["cameras"][cam] = {"clock_offset_s": d.offset_s - o_imu, "std_s": sd, "relative_to_imu_s": d.offset_s,
                                   "relative_std_s": d.std_s, "n_rates": d.n, "rms_rad_s": d.rms_rad_s}
    return offsets


#: the attitude refinement searches this far around the rates' estimate, at least (s)
REFINE_SPAN_S = 0.01
#: and the integrated gyro is compared with the poses over windows this long (s)
REFINE_WINDOW_S = 4.0


def smoothed_gyro_bias(imu: ImuSamples, meas: PoseMeasurements, T_imu_body: np.ndarray, noise: NoiseModel) -> np.ndarray:
    """The smoother's gyro bias at every IMU sample (IMU and poses on one clock).
    It follows the bias's drift, where the rates give one constant, and poses a
    few ms off in time hardly move it: their error, about omega times the
    shift, averages out."""
    f = fuse(imu, meas, meas.t, T_imu_body, noise, FusionOptions(smooth=True))
    return np.stack([np.interp(imu.t, meas.t, f.bias_gyro[:, j]) for j in range(3)], axis=1)


def refine_offset(attitude, t: np.ndarray, R: np.ndarray, cov: np.ndarray, R_imu_body: np.ndarray,
                  rates: OffsetEstimate) -> OffsetEstimate:
    """The rates' offset (IMU time - pose time) refined against the gyro's
    integrated attitude with every pose (``fusion.attitude_time_offset``); the
    rates' estimate stands when the refinement has too few poses or no
    minimum inside its span."""
    span = float(np.clip(3 * rates.std_s, REFINE_SPAN_S, 0.05))
    rot_var = np.trace(cov[:, 3:6, 3:6], axis1=1, axis2=2) / 3
    a = attitude_time_offset(attitude, t, R @ R_imu_body.T, rot_var, rates.offset_s, span_s=span,
                             window_s=REFINE_WINDOW_S)
    return rates if a is None else a


def refine_offsets(inputs: TrackInputs, offsets: dict) -> dict:
    """Each timed camera's offset refined against the gyro's attitude, with the
    smoother's gyro bias from a first pass on the rates' offsets. On the
    occlusion preset cam1, with few two-marker frames for rates, goes from
    2.3 ms off to 0.2 ms off (docs/benchmarks.md)."""
    imu, o_imu = inputs.imu, offsets["imu"]["time_offset_s"]
    R_ic = inputs.T_imu_cam[:3, :3]
    on_session = ImuSamples(imu.t - o_imu, imu.gyro, imu.accel)
    bias = smoothed_gyro_bias(on_session, measurements(inputs.cameras, offsets), inputs.T_imu_cam, inputs.noise)
    attitude = gyro_attitude(imu.t, imu.gyro, bias)  # once, for every camera
    out = {"imu": offsets["imu"], "cameras": {}}
    for cam, e in offsets["cameras"].items():
        if e.get("clock_offset_s") is None:
            out["cameras"][cam] = e
            continue
        c = inputs.cameras[cam]
        rates = OffsetEstimate(e["relative_to_imu_s"], e["relative_std_s"], e["n_rates"], e["rms_rad_s"])
        a = refine_offset(attitude, c.t, c.R, c.cov, R_ic, rates)
        sd = offsets["imu"]["std_s"]
        out["cameras"][cam] = {
            "clock_offset_s": a.offset_s - o_imu, "std_s": float(np.hypot(a.std_s, sd)) if sd is not None else None,
            "relative_to_imu_s": a.offset_s, "relative_std_s": a.std_s,
            "method": "gyro attitude" if a is not rates else "rates (the attitude refinement found no minimum)",
            "n_poses": a.n if a is not rates else None,
            "rates": {"relative_to_imu_s": e["relative_to_imu_s"], "relative_std_s": e["relative_std_s"],
                      "n_rates": e["n_rates"], "rms_rad_s": e["rms_rad_s"]}}
    return out


def refine_extrinsics(inputs: TrackInputs, offsets: dict) -> dict[str, dict]:
    """Each external camera's pose in the world re-estimated from the fused
    trajectory of the others: the IMU makes the rig self-calibrating.

    The world is the frame of the tag under the first timed camera, so that
    camera stays. For each other camera, the smoother runs on the IMU and the
    poses of every camera but that one; the camera's own poses of the on-board
    camera must then land on that trajectory, and the rigid correction that
    takes them there (a weighted Umeyama fit of the positions, the weights
    from both covariances, far-out pairs left out) is the camera's new
    pose. Returns {camera: {"T_correction": 4x4 (world from corrected world),
    "rotation_deg", "shift_m" (its angle and translation), "rms_before_m",
    "rms_after_m" (the poses' distance from the trajectory), "n"}};
    ``apply_extrinsics`` moves the poses."""
    from .evaluation import umeyama

    timed = [c for c in sorted(inputs.cameras) if offsets["cameras"].get(c, {}).get("clock_offset_s") is not None]
    imu = inputs.imu
    on_session = ImuSamples(imu.t - offsets["imu"]["time_offset_s"], imu.gyro, imu.accel)
    out = {}
    for cam in timed[1:]:
        others = {c: inputs.cameras[c] for c in timed if c != cam}
        meas = measurements(others, offsets)
        c = inputs.cameras[cam]
        tq = c.t + offsets["cameras"][cam]["clock_offset_s"]
        inside = (tq > meas.t[0]) & (tq < meas.t[-1])
        f = fuse(on_session, meas, tq[inside], inputs.T_imu_cam, inputs.noise, FusionOptions(smooth=True))
        src, dst = c.p[inside], f.p
        var = np.trace(c.cov[inside][:, 0:3, 0:3], axis1=1, axis2=2) / 3 + f.pos_std ** 2
        d0 = np.linalg.norm(dst - src, axis=1)
        keep = d0 < 5 * np.median(d0)
        # the positions fix it: they span the workspace
        R, t, _ = umeyama(src[keep], dst[keep], weights=1 / var[keep])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        d1 = np.linalg.norm(dst - (src @ R.T + t), axis=1)
        out[cam] = {"T_correction": T, "rotation_deg": float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec()))),
                    # the correction's translation (at the world's origin, the tag under the first camera)
                    "shift_m": float(np.linalg.norm(t)),
                    "rms_before_m": float(np.sqrt(np.mean(d0[keep] ** 2))),
                    "rms_after_m": float(np.sqrt(np.mean(d1[keep] ** 2))), "n": int(keep.sum())}
    return out


def apply_extrinsics(cameras: dict[str, CameraPoses], corrections: dict[str, dict]) -> dict[str, CameraPoses]:
    """The cameras' poses of the on-board camera with each camera's world pose
    corrected (left-multiplied; the covariances rotated with them)."""
    out = dict(cameras)
    for cam, corr in corrections.items():
        c, T = cameras[cam], corr["T_correction"]
        R, t = T[:3, :3], T[:3, 3]
        J = np.zeros((6, 6))
        J[:3, :3] = J[3:, 3:] = R
        out[cam] = CameraPoses(c.t, c.p @ R.T + t, R @ c.R, J @ c.cov @ J.T, c.n_markers)
    return out


def clock_offsets(inputs: TrackInputs) -> dict:
    """Every clock offset: the rates' and storage marker's estimates, then each
    camera refined against the gyro's attitude."""
    return refine_offsets(inputs, estimate_offsets(inputs))


def measurements(cameras: dict[str, CameraPoses], offsets: dict) -> PoseMeasurements:
    """Every timed camera's poses on the session clock, in time order."""
    parts = []
    for k, (cam, c) in enumerate(sorted(cameras.items())):
        off = offsets["cameras"].get(cam, {}).get("clock_offset_s")
        if off is not None:  # a camera that could not be timed is left out
            parts.append((c.t + off, c.p, c.R, c.cov, np.full(len(c.t), k)))
    t = np.concatenate([x[0] for x in parts])
    o = np.argsort(t, kind="stable")
    return PoseMeasurements(t[o], *(np.concatenate([x[i] for x in parts])[o] for i in range(1, 5)))


@dataclass
class Fused:
    """What a method gives at the query instants."""

    p: np.ndarray
    R: np.ndarray
    pos_std: np.ndarray
    rot_std_deg: np.ndarray
    since_update: np.ndarray
    gravity: np.ndarray | None = None
    gravity_std: np.ndarray | None = None
    imu_bias: dict | None = None
    accepted: int = 0
    rejected: int = 0


def fuse_with(method: str, imu: ImuSamples, meas: PoseMeasurements, t_query: np.ndarray, T_imu_body: np.ndarray,
              noise: NoiseModel) -> Fused:
    """The measured body's pose at ``t_query`` by ``method``; the IMU on the poses' clock."""
    if method not in METHODS:
        raise InputError(f"--method: '{method}' is not one of {', '.join(METHODS)}")
    n = len(t_query)
    if method == "markers":
        p, R, near = interpolate_markers(meas, t_query)
        return Fused(p, R, np.full(n, np.nan), np.full(n, np.nan), near)
    if method == "rl":
        f = fuse_rl(imu, meas, t_query, T_imu_body, noise)
        # no bias states, and the first gravity estimate stays fixed: no uncertainty to report
        return Fused(f.p, f.R, f.pos_std, f.rot_std_deg, f.since_update, f.gravity, None, None, f.accepted, f.rejected)
    f = fuse(imu, meas, t_query, T_imu_body, noise, FusionOptions(smooth=method == "smoother"))
    bias = {"gyro_rad_s": np.median(f.bias_gyro, axis=0).tolist(), "accel_m_s2": np.median(f.bias_accel, axis=0).tolist()}
    return Fused(f.p, f.R, f.pos_std, f.rot_std_deg, f.since_update, f.gravity, f.gravity_std, bias, f.accepted, f.rejected)


def track_with(inputs: TrackInputs, offsets: dict, method: str) -> TrackResult:
    """The trajectory at every on-board frame by ``method``, given the clock offsets."""
    meas = measurements(inputs.cameras, offsets)
    t = inputs.frame_times
    # outside the span of the marker poses nothing measured the pose: UMI's "lost"
    lost = (t < meas.t[0]) | (t > meas.t[-1])
    imu = inputs.imu
    on_session = ImuSamples(imu.t - offsets["imu"]["time_offset_s"], imu.gyro, imu.accel)
    f = fuse_with(method, on_session, meas, t, inputs.T_imu_cam, inputs.noise)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, 3], T[:, :3, :3] = f.p, f.R
    return TrackResult(method, t, T, f.pos_std, f.rot_std_deg, f.since_update, lost, offsets,
                       f.gravity, f.gravity_std, f.imu_bias, f.accepted, f.rejected)


def run_track(session_path: str | Path, method: str = "smoother", progress: ProgressFn = no_progress,
              max_imu_gap_s: float = 0.1, refine_rig: bool = False) -> TrackResult:
    """Estimate the clock offsets, fuse, write the trajectory files to ``output/``.
    With ``refine_rig`` the cameras but the first are re-posed against the
    others' fused trajectory first (``refine_extrinsics``), and
    ``output/rig_refined.json`` records them."""
    if method not in METHODS:
        raise InputError(f"--method: '{method}' is not one of {', '.join(METHODS)}")
    progress("track", 0, 3)
    inputs = load_track_inputs(session_path, max_imu_gap_s)
    offsets = clock_offsets(inputs)
    corrections = None
    if refine_rig:
        corrections = refine_extrinsics(inputs, offsets)
        inputs = dataclasses.replace(inputs, cameras=apply_extrinsics(inputs.cameras, corrections))
    progress("track", 1, 3)
    res = track_with(inputs, offsets, method)
    progress("track", 2, 3)
    res.outputs = write_track_outputs(inputs.session, res)
    if corrections is not None:
        res.outputs.append(write_refined_rig(inputs.session, corrections))
        res.rig_corrections = corrections
    progress("track", 3, 3)
    return res


def write_refined_rig(session: Session, corrections: dict[str, dict]) -> Path:
    """``output/rig_refined.json``: rig.json's layout, each refined camera's pose
    corrected, with the fit's residuals."""
    path = session.output / "rig.json"
    if not path.is_file():
        raise InputError(f"{path}: not found (run 'agrumi calibrate-rig {session.root}' first)")
    rig = formats.read_rig_json(path)
    cams = {}
    for cam, (T, off) in rig.items():
        c = corrections.get(cam)
        res = {} if c is None else {k: v for k, v in c.items() if k != "T_correction"}
        cams[cam] = (T if c is None else c["T_correction"] @ T, off, res)
    out = session.output / "rig_refined.json"
    formats.write_rig_json(out, cams, method="agrumi track --refine-rig: each camera but the first against the "
                                           "IMU and the other cameras' fused trajectory")
    return out


def write_track_outputs(session: Session, res: TrackResult) -> list[Path]:
    out = session.output
    p, R = res.T_world_cam[:, :3, 3], res.T_world_cam[:, :3, :3]
    q = Rotation.from_matrix(R).as_quat()
    q[q[:, 3] < 0] *= -1
    tcp = np.asarray(session.config.gripper.tcp_offset_m, float)
    header = f"agrumi track --method {res.method}: on-board camera in the world frame, session clock"
    paths = [out / "trajectory.tum", out / "tcp_trajectory.tum", out / "camera_trajectory.csv",
             out / "trajectory_quality.csv", out / "time_offsets.json"]
    formats.write_tum(paths[0], res.t, p, q, header)
    formats.write_tum(paths[1], res.t, p + np.einsum("nij,j->ni", R, tcp), q,
                      header.replace("on-board camera", "TCP (camera frame moved by gripper.tcp_offset_m)"))
    formats.write_umi_camera_trajectory(paths[2], res.t, p, q, res.lost)
    formats.write_csv(paths[3], ["t", "pos_std_m", "rot_std_deg", "since_update_s"],
                      np.column_stack([res.t, res.pos_std, res.rot_std_deg, res.since_update]))
    gravity = {} if res.gravity is None else {"gravity_world_m_s2": res.gravity.tolist(),
                                              "gravity_std_m_s2": None if res.gravity_std is None else res.gravity_std.tolist(),
                                              "imu_bias": res.imu_bias}
    formats.write_json(paths[4], {"method": res.method, **res.offsets, **gravity})
    return paths


# -- agrumi fuse: any IMU with any pose source ---------------------------------------------
@dataclass
class FuseResult:
    method: str
    t: np.ndarray
    fused: Fused
    time_offset_s: float  # IMU time - pose time
    time_offset_std_s: float | None
    n_imu: int
    n_poses: int
    outputs: list[Path] = field(default_factory=list)


def noise_model(**given: float | None) -> NoiseModel:
    """session.yaml's IMU noise densities (UMI's GoPro values) with any given ones
    instead; a non-positive one is an error."""
    from pydantic import ValidationError

    try:
        d = ImuNoise(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as e:
        x = e.errors()[0]
        raise InputError(f"IMU noise '{x['loc'][0]}': {x['msg']}, got {x.get('input')}") from None
    return NoiseModel(d.gyro_noise_density, d.accel_noise_density, d.gyro_random_walk, d.accel_random_walk)


def read_imu_any(path: Path, max_gap_s: float) -> ImuSamples:
    """``imu_data.json`` (accelerometer resampled at the gyro's instants) or an IMU CSV."""
    data = formats.read_imu_json(path) if path.suffix.lower() == ".json" else formats.read_imu_csv(path)
    g, a = data.gyro, data.accel
    for name, stream in (("GYRO", g), ("ACCL", a)):
        check_imu(stream.t_s, max_gap_s, f"{path}: {name}")
    acc = np.stack([np.interp(g.t_s, a.t_s, a.values[:, j]) for j in range(3)], axis=1)
    return ImuSamples(g.t_s, g.values, acc)


def run_fuse(imu_path: str | Path, poses_path: str | Path, out_path: str | Path, *, method: str = "smoother",
             T_body_imu: np.ndarray | None = None, time_offset_s: float = 0.0, estimate_offset: bool = False,
             offset_search_s: float = 1.0, noise: NoiseModel | None = None, rate_hz: float | None = None,
             max_imu_gap_s: float = 0.1, pos_std_m: float = 0.002, rot_std_deg: float = 0.2,
             quality_path: str | Path | None = None, progress: ProgressFn = no_progress) -> FuseResult:
    """Fuse an IMU with 6-DoF poses of a body it is rigidly mounted on, and write
    the body's poses (TUM) at the pose timestamps or at ``rate_hz``.

    ``T_body_imu`` is the IMU's pose in the body frame; ``time_offset_s`` is IMU
    time minus pose time (the starting guess when ``estimate_offset``). Poses
    without covariance columns get ``pos_std_m`` and ``rot_std_deg``."""
    imu_path, poses_path, out_path = Path(imu_path), Path(poses_path), Path(out_path)
    for p in (out_path, Path(quality_path) if quality_path else None):
        if p is not None and p.resolve() in (imu_path.resolve(), poses_path.resolve()):
            raise InputError(f"{p}: the output would overwrite an input; choose another path")
    if method not in METHODS:
        raise InputError(f"--method: '{method}' is not one of {', '.join(METHODS)}")
    if rate_hz is not None and not rate_hz > 0:
        raise InputError(f"--rate: expected a positive rate in Hz, got {rate_hz}")
    noise = noise or noise_model()
    progress("fuse", 0, 3)
    imu = read_imu_any(imu_path, max_imu_gap_s)
    t, xyz, q, cov = formats.read_pose_file(poses_path)
    if np.any(np.diff(t) < 0):
        k = int(np.flatnonzero(np.diff(t) < 0)[0])
        raise InputError(f"{poses_path}: pose timestamps go backwards at pose {k + 1} (t = {t[k + 1]:.6f} s after {t[k]:.6f} s)")
    if cov is None:
        cov = np.tile(np.diag([pos_std_m ** 2] * 3 + [np.radians(rot_std_deg) ** 2] * 3), (len(t), 1, 1))
    R = Rotation.from_quat(q).as_matrix()
    T_imu_body = np.linalg.inv(T_body_imu) if T_body_imu is not None else np.eye(4)
    offset, std = float(time_offset_s), None
    meas = PoseMeasurements(t, xyz, R, cov, np.zeros(len(t), int))
    if estimate_offset:
        lag, dt = _rate_lag(t)
        ta, tb, w = body_rates(t, R, 1.5 * dt, lag)
        if len(ta) < MIN_RATE_FRAMES:
            raise InputError(f"{poses_path}: only {len(ta)} pose pairs {RATE_WINDOW_S:g} s apart; {MIN_RATE_FRAMES} are "
                             "needed to estimate the time offset (give --time-offset instead)")
        R_ib = T_imu_body[:3, :3]
        e = estimate_time_offset(imu.t - offset, imu.gyro, ta, tb, w @ R_ib.T, span_s=offset_search_s)
        e = OffsetEstimate(offset + e.offset_s, e.std_s, e.n, e.rms_rad_s)
        bias = smoothed_gyro_bias(ImuSamples(imu.t - e.offset_s, imu.gyro, imu.accel), meas, T_imu_body, noise)
        e = refine_offset(gyro_attitude(imu.t, imu.gyro, bias), t, R, cov, R_ib, e)
        offset, std = e.offset_s, e.std_s
    progress("fuse", 1, 3)
    on_poses = ImuSamples(imu.t - offset, imu.gyro, imu.accel)
    if rate_hz is None:
        tq = np.unique(t)
    else:
        tq = t[0] + np.arange(int(np.floor((t[-1] - t[0]) * rate_hz)) + 1) / rate_hz
    f = fuse_with(method, on_poses, meas, tq, T_imu_body, noise)
    progress("fuse", 2, 3)
    res = FuseResult(method, tq, f, offset, std, len(imu.t), len(t))
    qo = Rotation.from_matrix(f.R).as_quat()
    qo[qo[:, 3] < 0] *= -1
    formats.write_tum(out_path, tq, f.p, qo, f"agrumi fuse --method {method}: {poses_path.name} with {imu_path.name}; "
                      f"IMU time - pose time = {offset:.6f} s")
    res.outputs.append(out_path)
    if quality_path:
        formats.write_csv(quality_path, ["t", "pos_std_m", "rot_std_deg", "since_update_s"],
                          np.column_stack([tq, f.pos_std, f.rot_std_deg, f.since_update]))
        res.outputs.append(Path(quality_path))
    progress("fuse", 3, 3)
    return res
