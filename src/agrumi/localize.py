"""``localize``: the on-board camera's pose in the world from the gripper's body markers.

In each external frame, every body marker the camera sees (cube faces and
lateral pieces together) enters one PnP over the layout in session.yaml
(``T_cam_marker``: each marker in the on-board camera frame), so the result is
directly T_extcam_oncam; the rig (``output/rig.json``) puts it in the world.

- One marker: IPPE's two solutions, the flipped one (the marker facing away)
  rejected; the frame is flagged ambiguous if the other fits nearly as well.
- Several markers: SQPnP (no planarity needed), then Levenberg-Marquardt.
- Corners: re-fitted from the marker's edges (``markers.refine_corners_by_edges``),
  as OpenCV's SUBPIX pulls a small marker's corners inwards.
- Covariance: sigma^2 (J^T J)^-1 of the pixel reprojection at the solution,
  with sigma the camera's corner noise (pooled over its multi-marker frames
  that it explains) or, for a frame it does not explain, that frame's own
  residual. It is the 6x6 covariance of
  [position (m), rotation (rad)] of the on-board camera, both perturbations
  in the world frame; along the camera's line of sight it is much larger.

The math takes and returns arrays; ``run_localize`` does the I/O.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from . import io
from .config import Session, load_session
from .detection import MarkerJob, detect_markers
from .errors import InputError
from .geometry import invert, transform_from_rt
from .markers import aruco_object_corners, planar_pose_candidates
from .progress import ProgressFn, no_progress


@dataclass(frozen=True)
class Layout:
    """The body markers: corners (4,3) of each in the on-board camera frame."""

    corners: dict[int, np.ndarray]
    T_oc_marker: dict[int, np.ndarray]
    sizes: dict[int, float]

    @classmethod
    def from_config(cls, gripper) -> Layout:
        T = {m.id: m.T_cam_marker.as_matrix() for m in gripper.body_markers}
        sizes = {m.id: m.size_m for m in gripper.body_markers}
        corners = {i: aruco_object_corners(sizes[i]) @ T[i][:3, :3].T + T[i][:3, 3] for i in T}
        return cls(corners, T, sizes)


@dataclass(frozen=True)
class PoseEstimate:
    T_cam_oc: np.ndarray  # the on-board camera in the external camera's frame
    n_markers: int
    rms_px: float
    ssr_px2: float  # sum of squared pixel residuals
    n_points: int
    J: np.ndarray  # (2 n_points, 6) d pixels / d [position, rotation] in the external camera frame
    ambiguous: bool
    #: an ambiguous single marker's other IPPE solution (T_cam_oc), for track to choose against the IMU
    T_alt: np.ndarray | None = None


def _faces_camera(T_cam_oc: np.ndarray, layout: Layout, ids) -> bool:
    """Every marker used faces the camera (ArUco z points out of the marker)."""
    for i in ids:
        T = T_cam_oc @ layout.T_oc_marker[i]
        if T[:3, 2] @ T[:3, 3] >= 0:
            return False
    return True


def _jacobian(camera, T: np.ndarray, X: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d pixels / d [dp, dtheta] with T -> (R Exp(dtheta) on the left, t + dp)."""
    R, t = T[:3, :3], T[:3, 3]
    # the base and the six perturbed copies of the points in one projection
    # (this ran for every posed external frame, one projection at a time)
    Xc = X @ R.T
    pts = [Xc + t] + [Xc + t + d for d in np.eye(3) * eps]
    pts += [X @ (cv2.Rodrigues(d)[0] @ R).T + t for d in np.eye(3) * eps]
    px, _ = camera.project(np.concatenate(pts))
    px = px.reshape(7, -1)
    return ((px[1:] - px[0]) / eps).T


def multi_marker_pose(corners_px: dict[int, np.ndarray], layout: Layout, camera, ambiguity_ratio: float = 2.0) -> PoseEstimate | None:
    """T_cam_oc from every body marker seen in one frame, or None if no solution
    has every marker facing the camera."""
    ids = sorted(i for i in corners_px if i in layout.corners)
    if not ids:
        return None
    X = np.concatenate([layout.corners[i] for i in ids])
    uv = np.concatenate([np.asarray(corners_px[i], float) for i in ids])
    rays = camera.unproject(uv)
    xy = (rays[:, :2] / rays[:, 2:3]).reshape(-1, 1, 2)
    cands: list[np.ndarray] = []
    ambiguous = False
    if len(ids) == 1:
        i = ids[0]
        sols = planar_pose_candidates(rays, aruco_object_corners(layout.sizes[i]))
        good = [(transform_from_rt(R, t) @ invert(layout.T_oc_marker[i]), e) for R, t, e in sols]
        good = [(T, e) for T, e in good if _faces_camera(T, layout, ids)]
        if len(good) > 1 and good[1][1] < ambiguity_ratio * max(good[0][1], 1e-9):
            ambiguous = True
        cands = [T for T, _ in good[:2]]
    else:
        ok, rv, tv = cv2.solvePnP(X, xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            rv, tv = cv2.solvePnPRefineLM(X, xy, np.eye(3), None, rv, tv)
            T = transform_from_rt(cv2.Rodrigues(rv)[0], tv.ravel())
            if _faces_camera(T, layout, ids):
                cands = [T]
    if not cands:
        return None
    T = cands[0]
    px, _ = camera.project(X @ T[:3, :3].T + T[:3, 3])
    r2 = np.sum((px - uv) ** 2, axis=1)
    return PoseEstimate(T, len(ids), float(np.sqrt(r2.mean())), float(r2.sum()), len(uv), _jacobian(camera, T, X), ambiguous,
                        cands[1] if ambiguous and len(cands) > 1 else None)


#: a frame whose residual the camera's corner noise explains less than 1 time
#: in 100 is a misfit (blur, a finger over a corner): its own residual sets its noise
MISFIT_QUANTILE = 0.99


@functools.lru_cache(maxsize=None)
def _misfit_ratio(dof: int) -> float:
    """chi2.ppf(MISFIT_QUANTILE, dof) / dof, once per dof: chi2.ppf costs
    0.2 ms a call and ran a dozen times per frame; scipy.special, not
    scipy.stats (a second to import here), and the same formula as chi2's."""
    from scipy.special import gammaincinv

    return float(2 * gammaincinv(dof / 2, MISFIT_QUANTILE)) / dof


def _misfit(s2: float, dof: int, sigma2: float) -> bool:
    return s2 > sigma2 * _misfit_ratio(dof)


def pooled_sigma_px(estimates: list[PoseEstimate], floor: float = 0.05) -> float:
    """The camera's corner noise: the pooled residual variance of its
    multi-marker frames (2N - 6 degrees of freedom each), leaving out the
    misfits, found by iterating from the median (a misfit depends on sigma)."""
    fr = [(e.ssr_px2 / (2 * e.n_points - 6), 2 * e.n_points - 6) for e in estimates if e.n_markers >= 2 and 2 * e.n_points > 6]
    if not fr:
        return 0.5
    s2 = float(np.median([a for a, _ in fr]))
    for _ in range(50):
        keep = [(a, k) for a, k in fr if not _misfit(a, k, s2)]
        new = sum(a * k for a, k in keep) / sum(k for _, k in keep)
        if abs(new - s2) < 1e-12:
            break
        s2 = new
    return max(float(np.sqrt(s2)), floor)


def frame_sigma_px(e: PoseEstimate, sigma_px: float) -> float:
    """A frame's corner noise: the camera's, or the frame's own residual when
    the frame is a misfit, so that its pose is trusted less."""
    dof = 2 * e.n_points - 6
    if dof <= 0:
        return sigma_px
    s2 = e.ssr_px2 / dof
    return float(np.sqrt(s2)) if _misfit(s2, dof, sigma_px**2) else sigma_px


def world_pose(e: PoseEstimate, T_world_cam: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """T_world_oc and its 6x6 covariance of [position, rotation] in the world frame."""
    info = e.J.T @ e.J
    cov_cam = frame_sigma_px(e, sigma_px) ** 2 * np.linalg.pinv(info)
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = T_world_cam[:3, :3]
    # The external camera's rotation carries both perturbations into the world
    # (position: t_w = R t_c + ..., rotation: R_w = R_wc Exp(d) R_c = Exp(R_wc d) R_wc R_c).
    return T_world_cam @ e.T_cam_oc, B @ cov_cam @ B.T


# -- the stage -------------------------------------------------------------------------
@dataclass
class LocalizeResult:
    rows: dict[str, list[dict]]  # per camera, one dict per frame
    sigma_px: dict[str, float]
    detections: dict  # per camera, detection.Detections: reusable with another rig
    outputs: list[Path] = field(default_factory=list)

    def posed(self, cam: str, min_markers: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """The frames of ``cam`` posed from at least ``min_markers`` markers: their
        times (camera clock), T_world_oc (N,4,4), covariances (N,6,6), marker
        counts and rows."""
        ok = [r for r in self.rows[cam] if r["T"] is not None and r["n_markers"] >= min_markers]
        if not ok:
            return np.zeros(0), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)), np.zeros(0, int), []
        return (np.array([r["t"] for r in ok]), np.stack([r["T"] for r in ok]), np.stack([r["cov"] for r in ok]),
                np.array([r["n_markers"] for r in ok]), ok)


def body_marker_jobs(session: Session, tracker: bool = True) -> dict[str, MarkerJob]:
    cfg = session.config
    ids = frozenset(m.id for m in cfg.gripper.body_markers)
    # The body markers are small in the external views (20-40 px): the coarse
    # search needs a 640-px-wide copy and OpenCV's default minimum size.
    opts = {"coarse_width": 640, "coarse_min_perimeter": 0.03, "coarse_every": 2, "full_every": 60} if tracker else None
    if opts is not None and len(cfg.gripper.body_markers) > 1:
        # they are all on the gripper: lost ones are looked for near the ones
        # seen, within their farthest spacing in marker sides, doubled for
        # foreshortening (a marker seen at 60 deg looks half as wide)
        centres = np.array([m.T_cam_marker.as_matrix()[:3, 3] for m in cfg.gripper.body_markers])
        spread = float(np.max(np.linalg.norm(centres[:, None] - centres[None], axis=2)))
        opts["group_reach"] = 2 * spread / min(m.size_m for m in cfg.gripper.body_markers) + 1
    # Edge-fitted corners: OpenCV's SUBPIX pulls a small marker's corners
    # 0.3 px inwards, which puts the pose about 1 cm too far at 1.2 m.
    return {n: MarkerJob(session.path(c.video), cfg.gripper.dictionary, ids, tracker=opts, edge_refine=True)
            for n, c in cfg.external_cameras.items()}


def localize_frames(session: Session, rig: dict[str, np.ndarray], progress: ProgressFn = no_progress,
                    tracker: bool = True, workers: int | None = None, detections: dict | None = None) -> LocalizeResult:
    """Every external frame posed with ``rig``. ``detections`` (a previous
    result's ``detections``) skips decoding and detecting again."""
    cfg = session.config
    if not cfg.gripper.body_markers:
        raise InputError(f"{session.root / 'session.yaml'}: gripper.body_markers is empty: nothing for the external cameras to localize")
    layout = Layout.from_config(cfg.gripper)
    if detections is None:
        jobs = body_marker_jobs(session, tracker)
        detections = dict(zip(jobs, detect_markers(list(jobs.values()), "localize: detect", progress, workers)))
    names, dets = list(detections), list(detections.values())
    rows, sigmas = {}, {}
    for name, d in zip(names, dets):
        cam = session.external_camera(name)
        ests = [multi_marker_pose({k: v["corners"] for k, v in t.items()}, layout, cam) for t in d.tag_dicts]
        sigma = sigmas[name] = pooled_sigma_px([e for e in ests if e is not None])
        out = []
        for i, (t, e) in enumerate(zip(d.times, ests)):
            if e is None:
                out.append({"frame": i, "t": float(t), "T": None, "cov": None, "n_markers": 0, "rms_px": np.nan, "ambiguous": False})
                continue
            T, cov = world_pose(e, rig[name], sigma)
            out.append({"frame": i, "t": float(t), "T": T, "cov": cov, "n_markers": e.n_markers, "rms_px": e.rms_px,
                        "ambiguous": e.ambiguous, "corners": {k: v["corners"] for k, v in d.tag_dicts[i].items()},
                        "T_alt": None if e.T_alt is None else rig[name] @ e.T_alt})
        rows[name] = out
    return LocalizeResult(rows, sigmas, detections)


def run_localize(session_path: str | Path, progress: ProgressFn = no_progress, rig_path: str | Path | None = None,
                 detections: dict | None = None) -> LocalizeResult:
    """Localize every external frame and write ``output/marker_poses.csv``
    (``detections``: those of an earlier run on the same session, e.g. the
    bundle adjustment's, so the videos are not decoded again)."""
    session = load_session(session_path)
    if len(session.config.external_cameras) < 2:
        raise InputError(f"{session.root / 'session.yaml'}: external_cameras: {len(session.config.external_cameras)} listed; "
                         "this stage needs two or more (an on-board-only session can be segmented and evaluated)")
    path = Path(rig_path) if rig_path else session.output / "rig.json"
    if not path.is_file():
        raise InputError(f"{path}: no rig calibration (run 'agrumi calibrate-rig {session.root}' first)")
    rig = {n: T for n, (T, _) in io.read_rig_json(path).items()}
    io.check_can_write(session.output / "marker_poses.csv", "marker poses")  # before the long work, not after
    from .realdata import check_stage_videos

    check_stage_videos(session, list(session.config.external_cameras))
    missing = sorted(set(session.config.external_cameras) - set(rig))
    if missing:
        raise InputError(f"{path}: cameras: no pose for {', '.join(missing)} (run 'agrumi calibrate-rig' again)")
    result = localize_frames(session, rig, progress, detections=detections)
    out = session.output / "marker_poses.csv"
    io.write_marker_poses(out, result.rows)
    result.outputs.append(out)
    return result


def shared_body_views(session: Session, rig: dict[str, np.ndarray], progress: ProgressFn = no_progress,
                      max_motion_m: float = 1e-3, max_views: int = 400) -> tuple[list, dict]:
    """Body-marker views for the bundle adjustment: instants where two or more
    cameras saw >= 2 markers while the gripper was so still that their frames,
    taken up to half a frame apart, see the same pose.

    The external cameras' clocks differ: their offset is found first, as the
    shift that best overlays their trajectories (each localized with the
    Nelder-Mead rig). Also returns the body-marker detections, for localize.
    """
    from .clocksync import relative_clock_offset  # here, not at import: it brings in numba's fusion (0.3 s by -X importtime)
    from .rig import BodyView

    res = localize_frames(session, rig, progress)
    layout = Layout.from_config(session.config.gripper)
    names = sorted(res.rows)
    tracks = {}
    for n in names:
        t, T, _, _, ok = res.posed(n, min_markers=2)
        tracks[n] = (t, T[:, :3, 3], ok)
    views, instant = [], 0
    ref = names[0]
    t0, p0, rows0 = tracks[ref]
    if len(t0) < 10:
        return [], res.detections
    speed0 = np.linalg.norm(np.gradient(p0, t0, axis=0), axis=1)
    for other in names[1:]:
        t1, p1, rows1 = tracks[other]
        if len(t1) < 10:
            continue
        off = relative_clock_offset(t0, p0, t1, p1)
        if off is None:
            continue
        # pairs of frames within half a frame of each other, the gripper still
        j = np.clip(np.searchsorted(t1 + off, t0), 1, len(t1) - 1)
        j = np.where(np.abs(t1[j - 1] + off - t0) < np.abs(t1[j] + off - t0), j - 1, j)
        # the gripper moves less than max_motion_m between the two frames,
        # allowing 10 ms for the error of the offset itself
        dt = np.abs(t1[j] + off - t0) + 0.01
        still = speed0 * dt < max_motion_m
        for a in np.flatnonzero(still)[:: max(1, int(still.sum() // max_views) + 1)]:
            b = j[a]
            for cam, row in ((ref, rows0[a]), (other, rows1[b])):
                ids = sorted(k for k in row["corners"] if k in layout.corners)
                views.append(BodyView(cam, instant, np.concatenate([row["corners"][k] for k in ids]),
                                      np.concatenate([layout.corners[k] for k in ids]), rows0[a]["T"]))
            instant += 1
    return views, res.detections
