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

from . import io
from .config import ImuNoise, Session, load_session
from .errors import InputError
from .clocksync import (
    MIN_RATE_FRAMES,
    RATE_WINDOW_S,
    CameraPoses,
    ClockInputs,
    OffsetEstimate,
    body_rates,
    estimate_time_offset,
    gyro_attitude,
    measurements,
    rate_lag,
    refine_offset,
    smoothed_gyro_bias,
)
from .clocksync import clock_offsets as _clock_offsets
from .fusion import (
    FusionOptions,
    ImuSamples,
    NoiseModel,
    PoseMeasurements,
    check_imu,
    fuse,
    interpolate_markers,
)
from .fusion_rl import fuse_rl
# the files track owns, written together (a file of an earlier run that this one
# does not write, the verdicts or the refined rig, is removed with them)
from .stages import TRACK_OUTPUTS
from .progress import ProgressFn, no_progress
from .video import VideoReader

METHODS = ("smoother", "eskf", "rl", "markers")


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
    #: the pose measurements' session times, and per pose its innovation and residual (chi-square per dof)
    meas_t: np.ndarray | None = None
    meas_source: np.ndarray | None = None  # index into the sorted camera names
    nis: np.ndarray | None = None
    pose_chi2: np.ndarray | None = None
    #: output/verdicts.json's content: {"session", "tasks": [...]}
    verdicts: dict | None = None


@dataclass
class TrackInputs:
    """What the fusion reads from a session, read once."""

    session: Session
    imu: ImuSamples  # on the IMU's clock
    cameras: dict[str, CameraPoses]
    T_imu_cam: np.ndarray
    noise: NoiseModel
    frame_times: np.ndarray  # session clock, one per on-board frame
    #: the on-board video's frame-to-frame rotation (N,3), from output/onboard_rotation.csv, or None
    video_rotation: np.ndarray | None = None
    #: per camera, its single-marker frames with two IPPE solutions (resolved after the clocks)
    ambiguous: dict = field(default_factory=dict)
    #: per camera, its place in the rig's position 1-sigma (m, rig.json; 0 for the reference camera)
    rig_std_m: dict = field(default_factory=dict)


@dataclass(frozen=True)
class AmbiguousPoses:
    """One camera's ambiguous single-marker frames, on its own clock: IPPE's two
    solutions of the on-board camera's pose in the world, one covariance."""

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    p_alt: np.ndarray
    R_alt: np.ndarray
    cov: np.ndarray


def load_imu(session: Session, max_gap_s: float) -> ImuSamples:
    """The on-board IMU on its own clock, the accelerometer resampled at the gyro's instants."""
    imu_cfg = session.config.onboard.imu
    if imu_cfg.source != "json":
        raise InputError(f"{session.root / 'session.yaml'}: onboard.imu.source '{imu_cfg.source}' is not readable yet; "
                         "expected 'json' (an imu_data.json)")
    return read_imu_any(session.path(imu_cfg.path), max_gap_s)


#: how far (s) the IMU may fall short of either end of the video: the GoPro's
#: IMU starts with the first frame; more than this is another clip's IMU file
IMU_COVER_SLACK_S = 1.0


def check_imu_covers_video(t_imu: np.ndarray, t_frames: np.ndarray, imu_path: Path, video_path: Path) -> None:
    if len(t_frames) == 0 or len(t_imu) == 0:
        return
    short = max(t_imu[0] - t_frames[0], t_frames[-1] - t_imu[-1])
    if short > IMU_COVER_SLACK_S:
        raise InputError(f"{imu_path}: the IMU covers {t_imu[0]:.2f}..{t_imu[-1]:.2f} s and the video {video_path} "
                         f"{t_frames[0]:.2f}..{t_frames[-1]:.2f} s; expected the IMU to cover the video (within "
                         f"{IMU_COVER_SLACK_S:g} s): is it another clip's IMU?")


def camera_poses(marker_poses: dict, cam: str) -> CameraPoses:
    """A camera's usable poses from marker_poses.csv: frames without a pose, or
    whose single marker is ambiguous, are left out."""
    d = marker_poses[cam]
    ok = (d["n_markers"] >= 1) & ~d["ambiguous"] & np.isfinite(d["x"])
    R = Rotation.from_quat(np.stack([d["qx"], d["qy"], d["qz"], d["qw"]], axis=1)[ok]).as_matrix()
    p = np.stack([d["x"], d["y"], d["z"]], axis=1)[ok]
    return CameraPoses(d["t"][ok], p, R, d["cov"][ok], d["n_markers"][ok])


def with_rig_uncertainty(c: CameraPoses, rig_cov: np.ndarray | None, T_world_cam: np.ndarray | None) -> CameraPoses:
    """A camera's poses with its place in the rig's uncertainty added
    (``rig.json``'s ``cov_6x6``, world-frame perturbations): a rig rotation
    error dtheta moves a pose r from the camera by -[r]x dtheta and turns it
    by dtheta. The error is the same for every pose of the camera, which a
    per-pose covariance cannot say; it makes the filter trust a poorly placed
    camera less than a well placed one, which is what matters."""
    if rig_cov is None or T_world_cam is None or not len(c.t) or not np.any(rig_cov):
        return c
    r = c.p - T_world_cam[:3, 3]
    J = np.tile(np.eye(6), (len(c.t), 1, 1))
    J[:, 0:3, 3:6] = -np.array([[np.zeros(len(r)), -r[:, 2], r[:, 1]], [r[:, 2], np.zeros(len(r)), -r[:, 0]],
                                [-r[:, 1], r[:, 0], np.zeros(len(r))]]).transpose(2, 0, 1)
    return dataclasses.replace(c, cov=c.cov + J @ rig_cov @ np.swapaxes(J, 1, 2))


def ambiguous_poses(marker_poses: dict, cam: str) -> AmbiguousPoses:
    """A camera's ambiguous frames that have both solutions (marker_poses.csv's alt_* columns)."""
    d = marker_poses[cam]
    ok = (d["n_markers"] >= 1) & d["ambiguous"] & np.isfinite(d["x"]) & np.isfinite(d["alt_x"])

    def pose(prefix: str):
        q = np.stack([d[f"{prefix}qx"], d[f"{prefix}qy"], d[f"{prefix}qz"], d[f"{prefix}qw"]], axis=1)[ok]
        R = Rotation.from_quat(q).as_matrix() if len(q) else np.zeros((0, 3, 3))
        return np.stack([d[f"{prefix}x"], d[f"{prefix}y"], d[f"{prefix}z"]], axis=1)[ok], R

    (p, R), (pa, Ra) = pose(""), pose("alt_")
    return AmbiguousPoses(d["t"][ok], p, R, pa, Ra, d["cov"][ok])


#: an ambiguous pose is resolved when the nearer solution is within this of
#: the fused rotation (deg) and the other at least RESOLVE_RATIO times further
RESOLVE_MAX_DEG, RESOLVE_RATIO = 8.0, 2.0


def resolve_ambiguous(inputs: TrackInputs, offsets: dict) -> tuple[dict[str, CameraPoses], dict]:
    """Each timed camera's ambiguous single-marker frames resolved against the
    smoother's trajectory from the unambiguous poses and the IMU: the IPPE
    solution whose rotation the trajectory confirms is added to the camera's
    poses. A camera that sees one marker at a time (cam1 low at the wall's
    foot: half its frames ambiguous) gets them back. Returns the cameras and
    {camera: {"ambiguous", "resolved"}}."""
    timed = {c for c, e in offsets["cameras"].items() if e.get("clock_offset_s") is not None}
    amb = {c: a for c, a in inputs.ambiguous.items() if c in timed and len(a.t)}
    if not amb:
        return inputs.cameras, {}
    imu = inputs.imu
    on_session = ImuSamples(imu.t - offsets["imu"]["time_offset_s"], imu.gyro, imu.accel)
    meas = measurements(inputs.cameras, offsets)
    tq = np.concatenate([a.t + offsets["cameras"][c]["clock_offset_s"] for c, a in amb.items()])
    f = fuse(on_session, meas, tq, inputs.T_imu_cam, inputs.noise, FusionOptions(smooth=True))
    out, stats, k = dict(inputs.cameras), {}, 0
    for cam, a in amb.items():
        Rf = f.R[k:k + len(a.t)]
        k += len(a.t)
        d1 = np.degrees(np.linalg.norm(Rotation.from_matrix(np.einsum("nji,njk->nik", Rf, a.R)).as_rotvec(), axis=1))
        d2 = np.degrees(np.linalg.norm(Rotation.from_matrix(np.einsum("nji,njk->nik", Rf, a.R_alt)).as_rotvec(), axis=1))
        first = d1 <= d2
        near, far = np.minimum(d1, d2), np.maximum(d1, d2)
        take = (near < RESOLVE_MAX_DEG) & (far > RESOLVE_RATIO * near)
        c = inputs.cameras[cam]
        p = np.where(first[:, None], a.p, a.p_alt)[take]
        R = np.where(first[:, None, None], a.R, a.R_alt)[take]
        t = np.concatenate([c.t, a.t[take]])
        o = np.argsort(t, kind="stable")
        out[cam] = CameraPoses(t[o], np.concatenate([c.p, p])[o], np.concatenate([c.R, R])[o],
                               np.concatenate([c.cov, a.cov[take]])[o], np.concatenate([c.n_markers, np.ones(int(take.sum()), int)])[o])
        stats[cam] = {"ambiguous": int(len(a.t)), "resolved": int(take.sum())}
    return out, stats


def timed_inputs(inputs: TrackInputs, offsets: dict | None = None) -> tuple[TrackInputs, dict]:
    """The clock offsets (``clock_offsets``, unless given), then the ambiguous
    poses resolved with them: the inputs every method fuses, and the offsets."""
    if offsets is None:
        offsets = clock_offsets(inputs)
    cameras, stats = resolve_ambiguous(inputs, offsets)
    offsets = {**offsets, "ambiguous_poses": stats}
    return dataclasses.replace(inputs, cameras=cameras), offsets


#: what time_offsets.json adds to the clock offsets (not an input of the fusion)
_RESULT_KEYS = ("method", "ambiguous_poses", "gravity_world_m_s2", "gravity_std_m_s2", "imu_bias")


def recorded_offsets(session: Session) -> tuple[dict, float] | None:
    """(the clock offsets, max_imu_gap_s) that ``agrumi track`` wrote to
    time_offsets.json, when its record says its inputs and outputs are as they
    are now; else None. ``evaluate`` and ``demo`` take them rather than search
    the clocks again: the search is most of ``track``'s time."""
    from .stages import STAGES, read_record, up_to_date

    rec = read_record(session, "track")
    path = session.output / "time_offsets.json"
    if rec is None or not path.is_file():
        return None
    params = rec.get("parameters") or {}
    if not up_to_date(session, STAGES["track"], params)[0]:
        return None
    d = io.read_json(path)
    if not isinstance(d, dict) or not isinstance(d.get("imu"), dict) or not isinstance(d.get("cameras"), dict):
        return None
    return {k: v for k, v in d.items() if k not in _RESULT_KEYS}, float(params.get("max_imu_gap_s", 0.1))


def session_inputs(session: Session) -> tuple[TrackInputs, dict]:
    """The inputs every method fuses and their clock offsets, as ``track``
    found them when its outputs are current (``recorded_offsets``), else searched again."""
    rec = recorded_offsets(session)
    if rec is None:
        return timed_inputs(load_track_inputs(session.root))
    offsets, max_gap = rec
    return timed_inputs(load_track_inputs(session.root, max_gap), offsets)


def load_track_inputs(session_path: str | Path, max_imu_gap_s: float = 0.1) -> TrackInputs:
    session = load_session(session_path)
    io.check_can_write(session.output, "output", folder=True)  # before the long work, not after
    mp_path = session.output / "marker_poses.csv"
    if not mp_path.is_file():
        raise InputError(f"{mp_path}: no marker poses (run 'agrumi localize {session.root}' first)")
    imu_cfg = session.config.onboard.imu
    marker_poses = io.read_marker_poses(mp_path)
    with VideoReader(session.path(session.config.onboard.video)) as r:
        frame_times = np.arange(len(r.index().pts)) / r.fps  # packets only, nothing decoded
    nz = imu_cfg.noise
    rig_path = session.output / "rig.json"
    rig_cov = io.read_rig_covariances(rig_path) if rig_path.is_file() else {}
    cameras = {c: with_rig_uncertainty(camera_poses(marker_poses, c), rig_cov.get(c), io.read_rig_json(rig_path)[c][0]
                                       if rig_cov.get(c) is not None else None) for c in sorted(marker_poses)}
    imu = load_imu(session, max_imu_gap_s)
    check_imu_covers_video(imu.t, frame_times, session.path(imu_cfg.path), session.path(session.config.onboard.video))
    return TrackInputs(session, imu, cameras,
                       imu_cfg.T_imu_cam.as_matrix(),
                       NoiseModel(nz.gyro_noise_density, nz.accel_noise_density, nz.gyro_random_walk, nz.accel_random_walk),
                       frame_times, video_rotation(session, len(frame_times)),
                       {c: ambiguous_poses(marker_poses, c) for c in sorted(marker_poses)},
                       {c: io.position_std_m(v) for c, v in rig_cov.items() if v is not None})


def video_rotation(session: Session, n_frames: int) -> np.ndarray | None:
    """``output/onboard_rotation.csv`` (from ``agrumi segment``) as (N,3), or
    None when segment has not written it or it is for another video."""
    path = session.output / "onboard_rotation.csv"
    if not path.is_file():
        return None
    d = io.read_csv(path, ["frame", "rx", "ry", "rz"])
    if len(d["frame"]) != n_frames:
        return None
    return np.stack([d["rx"], d["ry"], d["rz"]], axis=1)


def storage_views(session: Session) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The storage marker in the on-board video (``output/tag_detection.pkl``):
    session times, the camera's rotation in the marker's frame, and the marker's
    position in the camera's frame."""
    path = session.output / "tag_detection.pkl"
    if not path.is_file():
        return None
    sid = session.config.storage_marker.id
    t, R, x = [], [], []
    for f in io.read_tag_detection_pkl(path):
        tag = f["tag_dict"].get(sid)
        if tag is not None:
            t.append(float(f["time"]))
            R.append(cv2.Rodrigues(np.asarray(tag["rvec"], float).reshape(3))[0].T)
            x.append(np.asarray(tag["tvec"], float).reshape(3))
    return np.asarray(t), np.asarray(R).reshape(-1, 3, 3), np.asarray(x).reshape(-1, 3)


def refine_extrinsics(inputs: TrackInputs, offsets: dict, only: list[str] | None = None) -> dict[str, dict]:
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
        if only is not None and cam not in only:
            continue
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


def clock_inputs(inputs: TrackInputs) -> ClockInputs:
    n = len(inputs.frame_times)
    video = (inputs.frame_times, inputs.video_rotation) if inputs.video_rotation is not None else None
    position_only = {}
    for cam, a in inputs.ambiguous.items():
        cov = np.zeros_like(a.cov)
        cov[:, :3, :3] = a.cov[:, :3, :3]
        cov[:, 3:, 3:] = np.eye(3)  # a rotation of 1 rad std: the measurement is its position
        position_only[cam] = CameraPoses(a.t, a.p, a.R, cov, np.ones(len(a.t), int))
    return ClockInputs(inputs.imu, inputs.cameras, inputs.T_imu_cam, inputs.noise,
                       inputs.session.config.onboard.imu.time_offset_s, video if n else None, storage_views(inputs.session),
                       position_only)


def clock_offsets(inputs: TrackInputs) -> dict:
    """Every clock offset (``clocksync.clock_offsets``) from a session's inputs."""
    return _clock_offsets(clock_inputs(inputs))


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
    #: (M,) per pose measurement: its forward innovation and its residual
    #: against the output trajectory, each chi-square per dof (filters only)
    nis: np.ndarray | None = None
    pose_chi2: np.ndarray | None = None


def pose_residual_chi2(meas: PoseMeasurements, p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(M,) each pose's residual against a trajectory at its instant (p (M,3), R
    (M,3,3)), normalised by the pose's covariance, per degree of freedom."""
    from .fusion import so3_log

    r = np.concatenate([meas.p - p, so3_log(np.einsum("nij,nkj->nik", meas.R, R))], axis=1)
    return np.einsum("ni,nij,nj->n", r, np.linalg.inv(meas.cov), r) / 6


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
    # the pose instants too, for each pose's residual against the result
    f = fuse(imu, meas, np.concatenate([t_query, meas.t]), T_imu_body, noise, FusionOptions(smooth=method == "smoother"))
    bias = {"gyro_rad_s": np.median(f.bias_gyro[:n], axis=0).tolist(), "accel_m_s2": np.median(f.bias_accel[:n], axis=0).tolist()}
    return Fused(f.p[:n], f.R[:n], f.pos_std[:n], f.rot_std_deg[:n], f.since_update[:n], f.gravity, f.gravity_std, bias,
                 f.accepted, f.rejected, f.nis / 6, pose_residual_chi2(meas, f.p[n:], f.R[n:]))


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
                       f.gravity, f.gravity_std, f.imu_bias, f.accepted, f.rejected,
                       meas_t=meas.t, meas_source=meas.source, nis=f.nis, pose_chi2=f.pose_chi2)


def run_track(session_path: str | Path, method: str = "smoother", progress: ProgressFn = no_progress,
              max_imu_gap_s: float = 0.1, refine_rig: bool = False) -> TrackResult:
    """Estimate the clock offsets, fuse, write the trajectory files to ``output/``.
    With ``refine_rig`` the cameras but the first are re-posed against the
    others' fused trajectory first (``refine_extrinsics``), and
    ``output/rig_refined.json`` records them."""
    if method not in METHODS:
        raise InputError(f"--method: '{method}' is not one of {', '.join(METHODS)}")
    progress("track", 0, 3)
    inputs, offsets = timed_inputs(load_track_inputs(session_path, max_imu_gap_s))
    corrections = None
    if refine_rig:
        corrections = refine_extrinsics(inputs, offsets)
        inputs = dataclasses.replace(inputs, cameras=apply_extrinsics(inputs.cameras, corrections))
    progress("track", 1, 3)
    res = track_with(inputs, offsets, method)
    if not refine_rig and res.pose_chi2 is not None:
        inputs, res, corrections = check_rig(inputs, offsets, res)
    progress("track", 2, 3)
    res.verdicts = task_verdicts(inputs, res)
    res.outputs = write_track_outputs(inputs.session, res, corrections)
    if corrections is not None:
        res.rig_corrections = corrections
    progress("track", 3, 3)
    return res


#: a camera whose poses sit this far off the fused trajectory (median
#: chi-square per dof; about 0.8 where the rig is right) disagrees with the rig
RIG_DISAGREE_CHI2 = 3.0


def camera_fit(res: TrackResult, cameras: list[str]) -> dict[str, float]:
    """Each camera's median pose residual against the trajectory (chi-square per dof)."""
    out = {}
    for k, cam in enumerate(sorted(cameras)):
        m = res.meas_source == k
        if m.any():
            out[cam] = float(np.median(res.pose_chi2[m]))
    return out


def check_rig(inputs: TrackInputs, offsets: dict, res: TrackResult) -> tuple[TrackInputs, TrackResult, dict | None]:
    """When a camera's poses disagree with the fused trajectory (the rig put
    it in the wrong place: RIG_DISAGREE_CHI2), re-pose it against the IMU
    and the other cameras (``refine_extrinsics``, as ``--refine-rig``) and
    keep the correction if its poses then fit better. Either way the
    warnings in the offsets say so."""
    fit = camera_fit(res, list(inputs.cameras))
    timed = [c for c in sorted(inputs.cameras) if offsets["cameras"].get(c, {}).get("clock_offset_s") is not None]
    off = [c for c in timed[1:] if fit.get(c, 0.0) > RIG_DISAGREE_CHI2]
    if not off:
        return inputs, res, None
    corr = refine_extrinsics(inputs, offsets, only=off)
    trial_inputs = dataclasses.replace(inputs, cameras=apply_extrinsics(inputs.cameras, corr))
    trial = track_with(trial_inputs, offsets, res.method)
    after = camera_fit(trial, list(inputs.cameras))
    warnings = offsets.setdefault("warnings", [])
    if all(after.get(c, np.inf) < fit[c] for c in off):
        for c in off:
            warnings.append(f"{c}: its poses disagreed with the rig (median chi-square per dof {fit[c]:.1f}); re-posed by "
                            f"{corr[c]['shift_m'] * 1e3:.1f} mm, {corr[c]['rotation_deg']:.2f} deg against the IMU and the other "
                            f"cameras ({after[c]:.1f} after; output/rig_refined.json)")
        trial.offsets = offsets
        return trial_inputs, trial, corr
    for c in off:
        warnings.append(f"{c}: its poses disagree with the rig (median chi-square per dof {fit[c]:.1f}) and re-posing it "
                        "against the IMU did not help: check its calibration")
    return inputs, res, None


def write_refined_rig(session: Session, corrections: dict[str, dict], out_dir: Path | None = None) -> Path:
    """``rig_refined.json`` (in ``out_dir``, default ``output/``): rig.json's
    layout, each refined camera's pose corrected, with the fit's residuals."""
    path = session.output / "rig.json"
    if not path.is_file():
        raise InputError(f"{path}: not found (run 'agrumi calibrate-rig {session.root}' first)")
    rig = io.read_rig_json(path)
    cams = {}
    for cam, (T, off) in rig.items():
        c = corrections.get(cam)
        res = {} if c is None else {k: v for k, v in c.items() if k != "T_correction"}
        cams[cam] = (T if c is None else c["T_correction"] @ T, off, res)
    out = (out_dir or session.output) / "rig_refined.json"
    io.write_rig_json(out, cams, method="agrumi track --refine-rig: each camera but the first against the "
                                           "IMU and the other cameras' fused trajectory")
    return out


def write_track_outputs(session: Session, res: TrackResult, corrections: dict | None = None) -> list[Path]:
    """Every file of ``track`` (``corrections``: also ``rig_refined.json``),
    staged and moved into ``output/`` together."""
    with io.staged_outputs(session.output, "track", owned=TRACK_OUTPUTS) as out:
        paths = _write_track_files(out, session, res)
        if corrections is not None:
            paths.append(write_refined_rig(session, corrections, out))
    return io.final_paths(out, session.output, paths)


def _write_track_files(out: Path, session: Session, res: TrackResult) -> list[Path]:
    p, R = res.T_world_cam[:, :3, 3], res.T_world_cam[:, :3, :3]
    q = Rotation.from_matrix(R).as_quat()
    q[q[:, 3] < 0] *= -1
    tcp = np.asarray(session.config.gripper.tcp_offset_m, float)
    header = f"agrumi track --method {res.method}: on-board camera in the world frame, session clock"
    paths = [out / "trajectory.tum", out / "tcp_trajectory.tum", out / "camera_trajectory.csv",
             out / "trajectory_quality.csv", out / "time_offsets.json"]
    io.write_tum(paths[0], res.t, p, q, header)
    io.write_tum(paths[1], res.t, p + np.einsum("nij,j->ni", R, tcp), q,
                      header.replace("on-board camera", "TCP (camera frame moved by gripper.tcp_offset_m)"))
    io.write_umi_camera_trajectory(paths[2], res.t, p, q, res.lost)
    io.write_csv(paths[3], ["t", "pos_std_m", "rot_std_deg", "since_update_s"],
                      np.column_stack([res.t, res.pos_std, res.rot_std_deg, res.since_update]))
    gravity = {} if res.gravity is None else {"gravity_world_m_s2": res.gravity.tolist(),
                                              "gravity_std_m_s2": None if res.gravity_std is None else res.gravity_std.tolist(),
                                              "imu_bias": res.imu_bias}
    io.write_json(paths[4], {"method": res.method, **res.offsets, **gravity})
    if res.verdicts is not None:
        paths.append(out / "verdicts.json")
        io.write_json(paths[-1], res.verdicts)
    return paths


def task_verdicts(inputs: TrackInputs, res: TrackResult) -> dict:
    """Each task of ``segments.json`` (or, before ``agrumi segment``, the whole
    session as one span) judged ok / suspect / bad from the session's own
    consistency (``verdict.task_verdict``): the ``output/verdicts.json``
    layout."""
    from .verdict import TaskEvidence, roll_rates, storage_in_world, task_verdict

    session = inputs.session
    seg = session.output / "segments.json"
    tasks = io.read_segments(seg)["tasks"] if seg.is_file() else [
        {"index": None, "start_time": float(res.t[0]), "end_time": float(res.t[-1]), "complete": None}]
    p, R = res.T_world_cam[:, :3, 3], res.T_world_cam[:, :3, :3]
    roll = roll_rates(res.t, inputs.video_rotation, R) if inputs.video_rotation is not None else None
    views = storage_views(session)
    storage = center = None
    if views is not None and len(views[0]):
        storage = storage_in_world(res.t, p, R, views[0], views[2])
        ok = np.isfinite(storage[:, 0])
        center = np.median(storage[ok], axis=0) if ok.any() else None
    nis = res.nis if res.nis is not None else np.full(len(res.meas_t), np.nan)
    chi2 = res.pose_chi2 if res.pose_chi2 is not None else np.zeros(len(res.meas_t))
    clock = [w for w in res.offsets.get("warnings", [])]
    # each pose's camera's rig 1-sigma (the cameras sorted by name, as meas_source counts them)
    names = sorted(inputs.cameras)
    rig_std = (np.array([inputs.rig_std_m.get(c, 0.0) for c in names])
               if inputs.rig_std_m and res.meas_source is not None else None)
    out = []
    for task in tasks:
        a, b = task["start_time"], task["end_time"]
        f = (res.t >= a) & (res.t <= b)
        m = (res.meas_t >= a) & (res.meas_t <= b)
        sw = None if storage is None else storage[(views[0] >= a) & (views[0] <= b)]
        ev = TaskEvidence(res.t[f], res.pos_std[f], res.since_update[f], chi2[m], nis[m],
                          None if roll is None else roll[0][f], None if roll is None else roll[1][f], sw,
                          None if rig_std is None else rig_std[res.meas_source[m]])
        v = task_verdict(ev, clock, center)
        out.append({"index": task["index"], "start_time": a, "end_time": b, "complete": task.get("complete"), **v})
    worst = max((("ok", "suspect", "bad").index(v["verdict"]) for v in out), default=0)
    return {"method": res.method, "session": ("ok", "suspect", "bad")[worst], "clock_warnings": clock, "tasks": out}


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
    data = io.read_imu_json(path) if path.suffix.lower() == ".json" else io.read_imu_csv(path)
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
        if p is not None:
            io.check_can_write(p, "output")
    if method not in METHODS:
        raise InputError(f"--method: '{method}' is not one of {', '.join(METHODS)}")
    if rate_hz is not None and not rate_hz > 0:
        raise InputError(f"--rate: expected a positive rate in Hz, got {rate_hz}")
    noise = noise or noise_model()
    progress("fuse", 0, 3)
    imu = read_imu_any(imu_path, max_imu_gap_s)
    t, xyz, q, cov = io.read_pose_file(poses_path)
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
        lag, dt = rate_lag(t)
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
    io.write_tum(out_path, tq, f.p, qo, f"agrumi fuse --method {method}: {poses_path.name} with {imu_path.name}; "
                      f"IMU time - pose time = {offset:.6f} s")
    res.outputs.append(out_path)
    if quality_path:
        io.write_csv(quality_path, ["t", "pos_std_m", "rot_std_deg", "since_update_s"],
                          np.column_stack([tq, f.pos_std, f.rot_std_deg, f.since_update]))
        res.outputs.append(Path(quality_path))
    progress("fuse", 3, 3)
    return res
