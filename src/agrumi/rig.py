"""``calibrate-rig``: the external cameras in one frame, from the AprilTags they stand on.

Each external camera is mounted above a tag36h11 AprilTag (``T_tag_cam``, from
session.yaml) and sees the tags of the other cameras. A view of camera j's tag
by camera i measures T_ci_tagj, so with the mounts it measures where camera j
is relative to camera i; every ordered pair that sees each other gives one such
measurement per frame. As in the paper, the rig is the set of camera poses that
minimises the inconsistency of all these measurements, found with Nelder-Mead
(here over many frames, a Cauchy-robust cost, IPPE's flipped and ambiguous
solutions rejected first). ``refine_rig`` then goes further: a least-squares
bundle adjustment over the tag corners themselves (pixel errors, so depth and
lateral errors are weighed as the camera actually measures them) and, when the
gripper's body markers were seen by two cameras at once while it was still,
over those corners too. It is kept only if it reprojects held-out tag views
no worse than Nelder-Mead (``heldout_scores``, ``select_method``); otherwise
the result says so. ``rig_covariances`` tells how well each camera is placed.

World frame: the frame of the tag under ``cam0`` (docs/conventions.md).
The math here takes and returns arrays; ``run_calibrate_rig`` does the I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

from . import io
from .config import Session, load_session
from .errors import InputError
from .geometry import invert, rotation_angle_deg, transform_from_rt
from .markers import (
    apriltag_detector,
    apriltag_object_corners,
    planar_pose_candidates,
    refine_corners_by_edges,
)
from .progress import ProgressFn, no_progress
from .video import VideoReader

#: scales of the Nelder-Mead cost, about the per-view noise measured on simulated
#: sessions against the true rig: a tag's position is measured to ~2 mm, its
#: orientation only to ~1-3 deg (a small square seen from 2 m), so orientation
#: must not outweigh position
POSITION_SCALE_M = 0.002
ROTATION_SCALE_RAD = np.radians(2.0)

#: pupil-apriltags (the AprilTag C library) puts pixel centres at (i + 0.5, j + 0.5),
#: OpenCV and our camera models at (i, j) (AprilRobotics/apriltag issue 121): its raw
#: corners are half a pixel right of and below where the camera model puts them. On
#: quick simulated sessions (raw corners: the tag cells are under 7 px) their mean
#: offset from the true projection was (+0.40..0.49, +0.49..0.57) px, and removing it
#: cut the bundle-adjusted rig's rotation error from 0.13-0.22 deg to 0.004-0.11 deg
#: (six sessions). The edge-fitted corners come out in OpenCV's convention whatever
#: the starting corners, so the correction does not change them.
APRILTAG_PIXEL_OFFSET = 0.5

#: the frame-independent error of a tag corner (px), a floor under the one measured
#: from the residuals (``rig_covariances``): on six quick simulated sessions the mean
#: corner residual of each camera pair at the true rig (half-pixel offset removed)
#: was 0.06-0.26 px, RMS 0.15.
#: The tags are static, so every frame repeats it and averaging does not remove it;
#: and the rig's poses absorb most of it, so the residuals at the solution show
#: only part of it.
CORNER_BIAS_PX = 0.15

#: held-out comparison of Nelder-Mead and the bundle adjustment (``heldout_scores``)
HELDOUT_FOLDS = 2
#: the bundle adjustment is rejected when its held-out RMS is more than this
#: fraction above Nelder-Mead's. It is the better-founded estimate (each corner
#: weighed as the camera measures it, and the body markers), and the held-out
#: score hardly tells good rigs apart: both methods' scores are dominated by the
#: static corner errors every frame repeats (on one simulated session they
#: differed by 0.001 % while the adjustment's true error was 5 times smaller;
#: on another, the adjustment scored 2 % worse at half Nelder-Mead's true
#: error: 1.4 against 2.7 mm), so a difference within 5 % is a tie. Rejections
#: are for a clearly worse fit (a failed adjustment scores many times worse).
HELDOUT_TOLERANCE = 0.05
METHOD_NM = "nelder-mead"
METHOD_BA = "bundle adjustment"


@dataclass(frozen=True)
class TagObservation:
    """Camera ``cam`` saw the tag under camera ``owner`` in ``frame``."""

    cam: str
    owner: str
    frame: int
    corners: np.ndarray  # (4,2) pixels, pupil-apriltags' order
    T_cam_tag: np.ndarray  # the IPPE solution kept (4,4)
    err_rad: float
    alternative: np.ndarray | None = None  # the other solution, when the view is ambiguous
    position_only: bool = False  # ambiguous and undecided: only the tag's position is trusted


# -- single tag poses ------------------------------------------------------------------
def tag_pose(corners: np.ndarray, size_m: float, camera, ambiguity_ratio: float = 3.0) -> tuple[list[np.ndarray], float]:
    """The plausible T_cam_tag of a tag36h11 detection, best first, and the
    best one's angular RMS error.

    IPPE gives two solutions for a square. One is *flipped* when it puts the
    camera behind the tag (the tag's +z, into the tag, points back at the
    camera): it is discarded. The view is *ambiguous* when both face the
    camera, are more than 5 deg apart and fit within ``ambiguity_ratio`` of each
    other (a small, far, face-on tag does this): then both are returned, and
    the caller must decide (``resolve_ambiguous``).
    """
    rays = camera.unproject(np.asarray(corners, float))
    cands = [(R, t, e) for R, t, e in planar_pose_candidates(rays, apriltag_object_corners(size_m)) if R[:, 2] @ t > 0]
    if not cands:
        return [], np.inf
    R, t, err = cands[0]
    out = [transform_from_rt(R, t)]
    if len(cands) > 1:
        R2, t2, err2 = cands[1]
        if rotation_angle_deg(R, R2) > 5.0 and err2 < ambiguity_ratio * max(err, 1e-9):
            out.append(transform_from_rt(R2, t2))
    return out, err


def resolve_ambiguous(rig, mounts, obs: list[TagObservation], max_deg: float = 15.0) -> tuple[list[TagObservation], list[TagObservation]]:
    """Ambiguous views decided by the rig that the unambiguous ones give: keep
    the solution within ``max_deg`` of the prediction when the other is more
    than twice as far (IPPE's two solutions are usually tens of degrees
    apart, the first rig within a few); drop the view otherwise. A static tag seen in many frames makes this safe
    where a single view could not. Returns the views kept and those dropped."""
    kept, dropped = [], []
    for o in obs:
        if o.alternative is None:
            kept.append(o)
            continue
        if o.cam not in rig or o.owner not in rig:
            dropped.append(o)
            continue
        P = predicted_tag_pose(rig, mounts, o.cam, o.owner)
        a, b = (rotation_angle_deg(P[:3, :3], T[:3, :3]) for T in (o.T_cam_tag, o.alternative))
        if min(a, b) < max_deg and max(a, b) > 2 * min(a, b):
            kept.append(TagObservation(o.cam, o.owner, o.frame, o.corners, o.T_cam_tag if a < b else o.alternative, o.err_rad))
        else:
            # Both solutions put the tag's centre in the same place: keep that.
            kept.append(TagObservation(o.cam, o.owner, o.frame, o.corners, o.T_cam_tag, o.err_rad, position_only=True))
            dropped.append(o)
    return kept, dropped


# -- the rig from pose measurements (the paper's Nelder-Mead) ---------------------------
def _pack(T: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def _unpack(x: np.ndarray) -> np.ndarray:
    return transform_from_rt(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6])


def _unpack_many(x: np.ndarray) -> np.ndarray:
    """(N, 4, 4) from N packed poses (6N,): one Rotation call for all of them
    (one call per pose was most of the bundle adjustment's time)."""
    v = x.reshape(-1, 6)
    T = np.tile(np.eye(4), (len(v), 1, 1))
    if len(v):
        T[:, :3, :3] = Rotation.from_rotvec(v[:, :3]).as_matrix()
        T[:, :3, 3] = v[:, 3:]
    return T


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    return transform_from_rt(R, np.median(np.stack([T[:3, 3] for T in Ts]), axis=0))


def initial_rig(obs: list[TagObservation], mounts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """T_world_cam of every camera reachable from cam0 through the tags, chaining
    robust means of the measurements along a breadth-first tree."""
    edges: dict[tuple[str, str], list[np.ndarray]] = {}
    for o in obs:
        edges.setdefault((o.cam, o.owner), []).append(o.T_cam_tag)
    mean = {k: _mean_pose(v) for k, v in edges.items()}
    rig = {"cam0": mounts["cam0"]}  # the world is the tag under cam0
    grew = True
    while grew:
        grew = False
        for (i, j), T_i_tagj in mean.items():
            if i in rig and j not in rig:  # i sees j's tag: j = i * tag_j * mount_j
                rig[j] = rig[i] @ T_i_tagj @ mounts[j]
                grew = True
            elif j in rig and i not in rig:  # i sees the tag of j, already placed
                rig[i] = rig[j] @ invert(mounts[j]) @ invert(T_i_tagj)
                grew = True
    return rig


def predicted_tag_pose(rig: dict[str, np.ndarray], mounts: dict[str, np.ndarray], cam: str, owner: str) -> np.ndarray:
    """T_cam_tag of ``owner``'s tag as the rig predicts it."""
    return invert(rig[cam]) @ rig[owner] @ invert(mounts[owner])


def inconsistency(rig, mounts, obs: list[TagObservation]) -> tuple[np.ndarray, np.ndarray]:
    """Per observation: position (m) and rotation (rad) between the measured and
    the predicted tag pose (rotation 0 for a position-only view)."""
    return _inconsistency_fn(mounts, obs)(rig)


def _inconsistency_fn(mounts, obs: list[TagObservation]):
    """``inconsistency`` of a rig, with the observations stacked once (Nelder-Mead
    calls it thousands of times: one predicted pose per camera pair, then numpy)."""
    if not obs:
        return lambda rig: (np.zeros(0), np.zeros(0))
    pairs = sorted({(o.cam, o.owner) for o in obs})
    slot = {p: k for k, p in enumerate(pairs)}
    which = np.array([slot[(o.cam, o.owner)] for o in obs])
    measured = np.stack([o.T_cam_tag for o in obs])
    position_only = np.array([o.position_only for o in obs])

    def f(rig):
        P = np.stack([predicted_tag_pose(rig, mounts, c, w) for c, w in pairs])[which]
        dp = np.linalg.norm(P[:, :3, 3] - measured[:, :3, 3], axis=1)
        dr = np.where(position_only, 0.0, np.radians(rotation_angle_deg(P[:, :3, :3], measured[:, :3, :3])))
        return dp, dr

    return f


def nelder_mead_rig(obs: list[TagObservation], mounts: dict[str, np.ndarray], init: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The paper's estimate: camera poses minimising the robust (Cauchy) sum of
    the measured-vs-predicted tag pose inconsistencies, by Nelder-Mead. cam0 is
    fixed by its mount; the others' 6 pose parameters are free."""
    free = sorted(c for c in init if c != "cam0")
    if not free:
        return dict(init)
    # Optimise small corrections to the initial poses, so every parameter is
    # O(1 cm, 1 deg) and one initial simplex step suits them all.
    base = {c: init[c] for c in free}

    def rig_of(x):
        rig = {"cam0": init["cam0"]}
        for k, c in enumerate(free):
            rig[c] = base[c] @ _unpack(x[6 * k: 6 * k + 6])
        return rig

    incons = _inconsistency_fn(mounts, obs)

    def cost(x):
        dp, dr = incons(rig_of(x))
        return float(np.sum(np.log1p((dp / POSITION_SCALE_M) ** 2 + (dr / ROTATION_SCALE_RAD) ** 2)))

    n = 6 * len(free)
    x = np.zeros(n)
    for _ in range(3):  # restarts: Nelder-Mead can stall in 6N dimensions
        step = np.tile([np.radians(0.5)] * 3 + [0.01] * 3, len(free))
        simplex = np.vstack([x, x + np.diag(step)])
        res = minimize(cost, x, method="Nelder-Mead", options={"initial_simplex": simplex, "xatol": 1e-7, "fatol": 1e-9,
                                                               "maxiter": 4000 * n, "maxfev": 4000 * n, "adaptive": True})
        if np.linalg.norm(res.x - x) < 1e-6:
            x = res.x
            break
        x = res.x
    return rig_of(x)


# -- bundle adjustment (--refine) ------------------------------------------------------
@dataclass(frozen=True)
class BodyView:
    """Body-marker corners a camera saw at one instant: the gripper's pose there
    is shared by every view with the same ``instant``."""

    cam: str
    instant: int
    image_points: np.ndarray  # (N,2) pixels
    object_points: np.ndarray  # (N,3) in the on-board camera frame
    T_world_oc: np.ndarray  # initial guess


def refine_rig(rig: dict[str, np.ndarray], mounts: dict[str, np.ndarray], cameras: dict, tag_sizes: dict[str, float],
               obs: list[TagObservation], body: list[BodyView] = (), loss_scale_px: float = 1.0) -> tuple[dict[str, np.ndarray], dict]:
    """Least squares over pixel reprojection errors (Huber) of every tag corner
    and every shared body-marker corner; unknowns: the poses of cam1..N and of
    the gripper at each shared instant. Returns the rig and a summary."""
    free = sorted(c for c in rig if c != "cam0")
    instants = sorted({b.instant for b in body})
    slot = {k: i for i, k in enumerate(instants)}
    init_oc = {}
    for b in body:
        init_oc.setdefault(b.instant, b.T_world_oc)
    x0 = np.concatenate([np.zeros(6 * len(free)), np.zeros(6 * len(instants))])
    tag_corners = {o: apriltag_object_corners(s) for o, s in tag_sizes.items()}

    init_oc_arr = np.stack([init_oc[i] for i in instants]) if instants else np.zeros((0, 4, 4))

    def unpack(x):
        """(rig, (n_instants, 4, 4) gripper poses in the order of ``instants``)."""
        r = {"cam0": rig["cam0"]}
        off = 6 * len(free)
        for c, d in zip(free, _unpack_many(x[:off])):
            r[c] = rig[c] @ d
        return r, init_oc_arr @ _unpack_many(x[off:])

    # Residuals in batches (one projection per camera pair and per camera), in
    # the order of the observations: the loop version spent 60 s in numpy calls.
    pairs = sorted({(o.cam, o.owner) for o in obs})
    tag_groups = [(c, w, np.array([k for k, o in enumerate(obs) if (o.cam, o.owner) == (c, w)])) for c, w in pairs]
    measured = np.stack([o.corners for o in obs]) if obs else np.zeros((0, 4, 2))
    body_cams = sorted({b.cam for b in body})
    body_rows = {c: [k for k, b in enumerate(body) if b.cam == c] for c in body_cams}
    body_obj = {c: np.concatenate([body[k].object_points for k in body_rows[c]]) for c in body_cams}
    body_img = {c: np.concatenate([body[k].image_points for k in body_rows[c]]) for c in body_cams}
    body_inst = {c: np.concatenate([[slot[body[k].instant]] * len(body[k].object_points) for k in body_rows[c]]) for c in body_cams}
    # where each view's rows go in the residual vector (views in their given order)
    sizes = [b.image_points.size for b in body]
    starts = np.cumsum([0] + sizes)[:-1]
    body_pos = {c: np.concatenate([np.arange(starts[k], starts[k] + sizes[k]) for k in body_rows[c]]) for c in body_cams}

    def residuals(x):
        r, oc = unpack(x)
        tag_res = np.zeros((len(obs), 4, 2))
        for c, w, idx in tag_groups:
            T = predicted_tag_pose(r, mounts, c, w)
            px, _ = cameras[c].project(tag_corners[w] @ T[:3, :3].T + T[:3, 3])
            tag_res[idx] = px[None] - measured[idx]
        body_res = np.zeros(sum(sizes))
        for c in body_cams:
            T = (invert(r[c]) @ oc)[body_inst[c]]
            pc = np.einsum("nij,nj->ni", T[:, :3, :3], body_obj[c]) + T[:, :3, 3]
            px, _ = cameras[c].project(pc)
            body_res[body_pos[c]] = (px - body_img[c]).ravel()
        return np.concatenate([tag_res.ravel(), body_res])

    # Sparsity: a residual block depends on its camera's pose and, for the body,
    # on its instant's pose only.
    from scipy.sparse import lil_matrix

    rows = sum(8 for _ in obs) + sum(b.image_points.size for b in body)
    S = lil_matrix((rows, len(x0)), dtype=int)
    r0 = 0
    col = {c: 6 * k for k, c in enumerate(free)}
    for o in obs:
        for c in (o.cam, o.owner):
            if c in col:
                S[r0:r0 + 8, col[c]:col[c] + 6] = 1
        r0 += 8
    for b in body:
        n = b.image_points.size
        if b.cam in col:
            S[r0:r0 + n, col[b.cam]:col[b.cam] + 6] = 1
        j = 6 * len(free) + 6 * slot[b.instant]
        S[r0:r0 + n, j:j + 6] = 1
        r0 += n
    # lsmr's default tolerances (1e-6) gave inexact Gauss-Newton steps: the
    # adjustment crept for its 200 evaluations and stopped short of the minimum
    # (9 s on a quick session); with tight ones it converges in 10-20 (1.5 s).
    res = least_squares(residuals, x0, jac_sparsity=S, loss="huber", f_scale=loss_scale_px, x_scale="jac", max_nfev=200,
                        tr_options={"atol": 1e-12, "btol": 1e-12})
    r, _ = unpack(res.x)
    e = res.fun.reshape(-1, 2)
    n_tag = 4 * len(obs)
    return r, {"tag_reprojection_px_rms": float(np.sqrt(np.mean(np.sum(e[:n_tag] ** 2, 1)))) if n_tag else None,
               "body_reprojection_px_rms": float(np.sqrt(np.mean(np.sum(e[n_tag:] ** 2, 1)))) if len(e) > n_tag else None,
               "body_instants": len(instants), "body_views": len(body)}


def tag_reprojection_rms(rig, mounts, cameras, tag_sizes, obs: list[TagObservation], cam: str) -> float | None:
    """RMS pixel distance between the corners camera ``cam`` detected and where
    the rig puts them."""
    e = []
    for o in obs:
        if o.cam == cam:
            T = predicted_tag_pose(rig, mounts, o.cam, o.owner)
            px, _ = cameras[o.cam].project(apriltag_object_corners(tag_sizes[o.owner]) @ T[:3, :3].T + T[:3, 3])
            e.append(np.sum((px - o.corners) ** 2, 1))
    return float(np.sqrt(np.mean(np.concatenate(e)))) if e else None


# -- how good the rig is -----------------------------------------------------------------
def _predicted_corners(rig, mounts, cameras, tag_sizes, pairs: list[tuple[str, str]]) -> np.ndarray:
    """(P,8): the pixels of the four corners of ``owner``'s tag in ``cam``, per pair."""
    out = np.empty((len(pairs), 8))
    for k, (c, w) in enumerate(pairs):
        T = predicted_tag_pose(rig, mounts, c, w)
        out[k] = cameras[c].project(apriltag_object_corners(tag_sizes[w]) @ T[:3, :3].T + T[:3, 3])[0].ravel()
    return out


def _perturbed(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """T_world_cam moved by d = [position (m), rotation (rad)], both in the world
    frame (the convention of marker_poses.csv's covariance)."""
    U = T.copy()
    U[:3, :3] = Rotation.from_rotvec(d[3:]).as_matrix() @ T[:3, :3]
    U[:3, 3] = T[:3, 3] + d[:3]
    return U


def rig_covariances(rig, mounts, cameras, tag_sizes, obs: list[TagObservation],
                    bias_floor_px: float = CORNER_BIAS_PX) -> tuple[dict[str, np.ndarray | None], dict]:
    """The 6x6 covariance of [position (m), rotation (rad)] (world frame) of each
    camera's T_world_cam, cam0's zero (it defines the world), from the
    Gauss-Newton information of the tag-corner reprojection at ``rig``.

    Why this and not the spread of per-frame estimates: the tags are static, so
    the frames of one camera pair show the same corners again and their errors
    are mostly common to all frames (the detector's bias on that view); the
    spread across frames only measures the sensor noise, and the usual
    sigma^2 (J^T J)^-1 over every view, which takes the views as independent,
    gave position sigmas 1.5 to 30 times smaller than the true errors on
    simulated sessions. So each camera
    pair counts as one measurement of its 8 corner coordinates, the mean over
    its n views, with variance bias^2 + noise^2 / n: ``noise`` is the
    frame-to-frame scatter of the detected corners, ``bias`` the pair means'
    residual at the solution (degrees of freedom: 8 per pair minus the 6 per
    free camera), but at least ``bias_floor_px`` (``CORNER_BIAS_PX``: the poses
    absorb most of a bias, so the residuals understate it). The Jacobian is
    numerical (central differences, 12 projections per free camera and pair).
    The body-marker views of the bundle adjustment are left out: the covariance
    errs on the large side for it. Returns {camera: (6,6) or None when the
    information is singular} and the noise figures used.
    """
    free = sorted(c for c in rig if c != "cam0")
    pairs = sorted({(o.cam, o.owner) for o in obs})
    measured = [np.stack([o.corners.ravel() for o in obs if (o.cam, o.owner) == p]) for p in pairs]
    n_views = np.array([len(m) for m in measured], float)
    dof_noise = 8 * int(np.sum(n_views - 1))
    noise2 = sum(float(np.sum((m - m.mean(0)) ** 2)) for m in measured) / dof_noise if dof_noise else 0.0
    mean_res = _predicted_corners(rig, mounts, cameras, tag_sizes, pairs) - np.stack([m.mean(0) for m in measured])
    n = 6 * len(free)
    dof_bias = max(8 * len(pairs) - n, 1)
    bias2_measured = max(float(np.sum(mean_res ** 2)) / dof_bias - noise2 * float(np.mean(1 / n_views)), 0.0)
    bias2 = max(bias2_measured, bias_floor_px ** 2)
    J = np.zeros((len(pairs), 8, n))
    for k, c in enumerate(free):
        for a in range(6):
            d = np.zeros(6)
            d[a] = 1e-6
            plus = _predicted_corners({**rig, c: _perturbed(rig[c], d)}, mounts, cameras, tag_sizes, pairs)
            minus = _predicted_corners({**rig, c: _perturbed(rig[c], -d)}, mounts, cameras, tag_sizes, pairs)
            J[:, :, 6 * k + a] = (plus - minus) / 2e-6
    H = np.einsum("p,pki,pkj->ij", 1 / (bias2 + noise2 / n_views), J, J)
    out: dict[str, np.ndarray | None] = {"cam0": np.zeros((6, 6))}
    try:
        cov = np.linalg.inv(H)
        ok = np.all(np.isfinite(cov)) and np.linalg.cond(H) < 1e12
    except np.linalg.LinAlgError:
        ok = False
    for k, c in enumerate(free):
        out[c] = 0.5 * (cov[6 * k:6 * k + 6, 6 * k:6 * k + 6] + cov[6 * k:6 * k + 6, 6 * k:6 * k + 6].T) if ok else None
    return out, {"method": "tag-corner Gauss-Newton information, one measurement per camera pair (bias^2 + noise^2 / views)",
                 "corner_noise_px": float(np.sqrt(noise2)), "corner_bias_px": float(np.sqrt(bias2)),
                 "corner_bias_measured_px": float(np.sqrt(bias2_measured)), "corner_bias_floor_px": float(bias_floor_px),
                 "camera_pairs": len(pairs)}


def covariance_stds(cov: np.ndarray | None) -> tuple[float | None, float | None]:
    """(position std m, rotation std deg) of a 6x6 pose covariance: the square
    roots of the traces of its blocks, the RMS 3-D errors it predicts."""
    if cov is None:
        return None, None
    return float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))), float(np.degrees(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0))))


def heldout_folds(obs: list[TagObservation], folds: int = HELDOUT_FOLDS) -> np.ndarray:
    """The fold of each view: each camera pair's views in frame order, cut into
    ``folds`` consecutive runs (the first half of the video and the second, for
    two), so that every pair is in every fold when it has that many views."""
    fold = np.zeros(len(obs), int)
    by_pair: dict[tuple[str, str], list[int]] = {}
    for k, o in enumerate(obs):
        by_pair.setdefault((o.cam, o.owner), []).append(k)
    for idx in by_pair.values():
        idx.sort(key=lambda k: obs[k].frame)
        for r, k in enumerate(idx):
            fold[k] = r * folds // len(idx)
    return fold


def heldout_scores(obs: list[TagObservation], mounts, cameras, tag_sizes, body: list[BodyView] = (),
                   folds: int = HELDOUT_FOLDS) -> dict:
    """Nelder-Mead and the bundle adjustment judged on tag views they did not use:
    for each fold, both are fitted on the other folds' views (Nelder-Mead from the
    initial rig of those views, the adjustment from that Nelder-Mead rig, with
    every body-marker view, which are not scored), and the corners of the fold's
    views are reprojected with each. Returns the pooled held-out RMS (px) of each
    method (None when no fold could be fitted: a camera seen in one fold only),
    the folds fitted and the views scored."""
    fold = heldout_folds(obs, folds)
    sq = {METHOD_NM: [], METHOD_BA: []}
    fitted = []
    names = set(mounts)
    for f in range(folds):
        train = [o for o, g in zip(obs, fold) if g != f]
        test = [o for o, g in zip(obs, fold) if g == f]
        # as the whole rig's: the initial rig from the views whose orientation is trusted, if they reach every camera
        start = initial_rig([o for o in train if not o.position_only], mounts)
        if set(start) != names:
            start = initial_rig(train, mounts)
        if not test or set(start) != names:
            continue
        nm = nelder_mead_rig(train, mounts, start)
        ba, _ = refine_rig(nm, mounts, cameras, tag_sizes, train, body)
        for method, r in ((METHOD_NM, nm), (METHOD_BA, ba)):
            pairs = sorted({(o.cam, o.owner) for o in test})
            pred = dict(zip(pairs, _predicted_corners(r, mounts, cameras, tag_sizes, pairs)))
            sq[method] += [np.sum((pred[(o.cam, o.owner)].reshape(4, 2) - o.corners) ** 2, 1) for o in test]
        fitted.append(f)
    rms = {m: float(np.sqrt(np.mean(np.concatenate(v)))) if v else None for m, v in sq.items()}
    return {"heldout_px_rms": rms, "folds": folds, "folds_fitted": len(fitted),
            "heldout_views": int(sum(np.sum(fold == f) for f in fitted))}


def select_method(scores: dict, tolerance: float = HELDOUT_TOLERANCE) -> tuple[str, str | None]:
    """The method to keep from ``heldout_scores`` and the warning to give, if any:
    the bundle adjustment unless its held-out RMS is more than ``tolerance``
    (a fraction) above Nelder-Mead's."""
    nm, ba = scores["heldout_px_rms"][METHOD_NM], scores["heldout_px_rms"][METHOD_BA]
    if nm is None or ba is None:
        return METHOD_BA, ("calibrate-rig: the bundle adjustment could not be checked on held-out tag views (a camera "
                           "pair is seen in too few frames to split them); it is kept unchecked")
    if ba > nm * (1 + tolerance):
        return METHOD_NM, (f"calibrate-rig: the bundle adjustment was rejected: on held-out tag views it reprojects "
                           f"the corners to {ba:.3f} px RMS, Nelder-Mead to {nm:.3f} px; rig.json holds the Nelder-Mead rig")
    return METHOD_BA, None


# -- the stage -------------------------------------------------------------------------
@dataclass
class RigResult:
    rig: dict[str, np.ndarray]
    residuals: dict[str, dict]
    observations: list[TagObservation]
    rejected: dict[str, dict[str, int]]
    refine: dict | None = None
    body_detections: dict | None = None  # with refine: the body markers found, for run_localize
    outputs: list[Path] = field(default_factory=list)
    method: str = METHOD_NM  # the estimate kept: METHOD_NM or METHOD_BA
    covariances: dict[str, np.ndarray | None] = field(default_factory=dict)  # 6x6 [position m, rotation rad], world frame
    uncertainty: dict | None = None  # the noise figures behind the covariances (rig_covariances)
    selection: dict | None = None  # with refine: the held-out comparison (heldout_scores) and the method kept
    warnings: list[str] = field(default_factory=list)  # for the user: e.g. the bundle adjustment was rejected


def detect_tags(session: Session, n_frames: int = 60, progress: ProgressFn = no_progress) -> tuple[list[TagObservation], dict, dict]:
    """The other cameras' tags in ``n_frames`` frames spread over each external
    video. Returns the kept observations, the count of frames checked per camera
    and the count rejected per camera and reason."""
    cfg = session.config
    owners = {c.tag.id: name for name, c in cfg.external_cameras.items()}
    det = apriltag_detector()  # one thread is enough: after the first sighting it reads small windows
    obs, checked, rejected = [], {}, {}
    for name, ec in cfg.external_cameras.items():
        cam = session.external_camera(name)
        rej = rejected.setdefault(name, {"flipped": 0, "ambiguous": 0})
        known: dict[int, np.ndarray] = {}
        with VideoReader(session.path(ec.video)) as r:
            n = r.n_frames or 0
            take = set(np.linspace(0, max(n - 1, 0), min(n_frames, n) if n else n_frames).round().astype(int).tolist())
            checked[name] = 0
            for i, gray in enumerate(r.frames(gray=True)):
                if n and i not in take:
                    continue
                if not n and i % 10:
                    continue
                checked[name] += 1
                # The tags do not move: once seen, look for them in a window
                # around where they were (20x cheaper), and search the whole
                # frame every tenth time only, for a tag hidden at first.
                if known and checked[name] % 10:
                    found = [f for c in known.values() for f in _detect_in_window(det, gray, c)]
                else:
                    found = [(int(d.tag_id), np.asarray(d.corners, float)) for d in det.detect(np.ascontiguousarray(gray))]
                for tag_id, corners in found:
                    owner = owners.get(tag_id)
                    if owner is None or owner == name:
                        continue
                    known[tag_id] = corners
                    corners = corners - APRILTAG_PIXEL_OFFSET  # into the camera models' pixel convention
                    # Edge-fitted corners, on tags big enough for it (cells of 7 px
                    # or more): with 8.4-px cells (20 cm at 2.1 m, f = 700 px)
                    # they cut the rig error several times; with 5-px cells
                    # (f = 440 px) every view became ambiguous.
                    if np.linalg.norm(corners[0] - corners[1]) / 8 >= 7.0:  # tag36h11: 8 cells, border included
                        corners = refine_corners_by_edges(gray, corners, cells=8)
                    Ts, err = tag_pose(corners, cfg.external_cameras[owner].tag.size_m, cam)
                    if not Ts:
                        rej["flipped"] += 1
                        continue
                    obs.append(TagObservation(name, owner, i, corners, Ts[0], err, Ts[1] if len(Ts) > 1 else None))
                progress(f"calibrate-rig: tags {name}", checked[name], len(take) if n else checked[name])
    return obs, checked, rejected


def _detect_in_window(det, gray: np.ndarray, corners: np.ndarray, grow: float = 1.0) -> list[tuple[int, np.ndarray]]:
    lo, hi = corners.min(0), corners.max(0)
    pad = grow * max(hi - lo) + 10
    x0, y0 = np.maximum(np.floor(lo - pad).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(hi + pad).astype(int), [gray.shape[1], gray.shape[0]])
    crop = np.ascontiguousarray(gray[y0:y1, x0:x1])
    return [(int(d.tag_id), np.asarray(d.corners, float) + [x0, y0]) for d in det.detect(crop)]


def run_calibrate_rig(session_path: str | Path, refine: bool = False, n_frames: int = 60,
                      progress: ProgressFn = no_progress) -> RigResult:
    """Estimate the rig, write ``output/rig.json`` and return it."""
    session = load_session(session_path)
    if len(session.config.external_cameras) < 2:
        raise InputError(f"{session.root / 'session.yaml'}: external_cameras: {len(session.config.external_cameras)} listed; "
                         "this stage needs two or more (an on-board-only session can be segmented and evaluated)")
    io.check_can_write(session.output / "rig.json", "rig calibration")  # before the long work, not after
    from .realdata import check_stage_videos

    check_stage_videos(session, list(session.config.external_cameras))
    cfg = session.config
    mounts = {n: c.tag.T_tag_cam.as_matrix() for n, c in cfg.external_cameras.items()}
    obs, checked, rejected = detect_tags(session, n_frames, progress)
    seen_by = {n: sum(1 for o in obs if o.owner == n) for n in cfg.external_cameras}
    for name, ec in cfg.external_cameras.items():
        if len(cfg.external_cameras) > 1 and not any(o.cam == name for o in obs):
            others = [c.tag.id for n, c in cfg.external_cameras.items() if n != name]
            raise InputError(f"{session.path(ec.video)}: camera {name} never sees the tag of another camera (tag36h11 ids "
                             f"{others}) in the {checked[name]} frames checked")
        if len(cfg.external_cameras) > 1 and seen_by[name] == 0:
            raise InputError(f"{session.path(ec.video)}: no other camera ever sees the tag of {name} (tag36h11 id "
                             f"{ec.tag.id}) in the frames checked")
    clear = [o for o in obs if o.alternative is None]
    init = initial_rig(clear, mounts)
    if set(init) != set(cfg.external_cameras):  # some camera is reached through ambiguous views only
        init = initial_rig(clear + [o for o in obs if o.alternative is not None], mounts)
    n_ambiguous = {n: sum(1 for o in obs if o.cam == n and o.alternative is not None) for n in rejected}
    obs, dropped = resolve_ambiguous(init, mounts, obs)
    for name in rejected:
        rejected[name]["ambiguous_resolved"] = n_ambiguous[name] - sum(1 for o in dropped if o.cam == name)
        rejected[name]["ambiguous"] = sum(1 for o in dropped if o.cam == name)
    missing = sorted(set(cfg.external_cameras) - set(init))
    if missing:
        raise InputError(f"session.yaml: external_cameras: {', '.join(missing)} cannot be linked to cam0 through the tags seen")
    rig = nelder_mead_rig(obs, mounts, init)
    cams = {n: session.external_camera(n) for n in cfg.external_cameras}
    sizes = {n: c.tag.size_m for n, c in cfg.external_cameras.items()}
    summary = body_detections = selection = None
    method, warnings = METHOD_NM, []
    if refine:
        from .localize import shared_body_views

        body, body_detections = shared_body_views(session, rig, progress)
        ba, summary = refine_rig(rig, mounts, cams, sizes, obs, body)
        # Never a rig worse than Nelder-Mead's without saying so: both methods
        # refitted without one fold of the tag views and scored on it.
        progress("calibrate-rig: held-out check", 0, 1)
        selection = heldout_scores(obs, mounts, cams, sizes, body)
        method, warning = select_method(selection)
        progress("calibrate-rig: held-out check", 1, 1)
        selection = {"kept": method, "rule": f"the bundle adjustment unless its held-out tag-corner RMS is more than "
                     f"{HELDOUT_TOLERANCE:.0%} above Nelder-Mead's", "tolerance": HELDOUT_TOLERANCE, **selection}
        if warning:
            warnings.append(warning)
        if method == METHOD_BA:
            rig = ba
    covariances, uncertainty = rig_covariances(rig, mounts, cams, sizes, obs)
    dp, dr = inconsistency(rig, mounts, obs)
    residuals = {}
    po = np.array([o.position_only for o in obs])
    for name in cfg.external_cameras:
        m = np.array([o.cam == name for o in obs])
        residuals[name] = {
            "tag_views": int(m.sum()),
            "frames_checked": checked[name],
            "rejected": rejected[name],
            "position_inconsistency_m_median": float(np.median(dp[m])) if m.any() else None,
            "rotation_inconsistency_deg_median": float(np.degrees(np.median(dr[mr]))) if (mr := m & ~po).any() else None,
            "position_only_views": int((m & po).sum()),
            "tag_reprojection_px_rms": tag_reprojection_rms(rig, mounts, cams, sizes, obs, name),
        }
    result = RigResult(rig, residuals, obs, rejected, summary, body_detections, method=method, covariances=covariances,
                       uncertainty=uncertainty, selection=selection, warnings=warnings)
    path = session.output / "rig.json"
    io.write_rig_json(path, {n: (rig[n], None, residuals[n]) for n in cfg.external_cameras},
                           covariances={n: covariances.get(n) for n in cfg.external_cameras},
                           method="nelder-mead + bundle adjustment" if method == METHOD_BA else "nelder-mead",
                           refine=summary, selection=selection, uncertainty=uncertainty)
    result.outputs.append(path)
    return result
