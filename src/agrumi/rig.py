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
over those corners too.

World frame: the frame of the tag under ``cam0`` (docs/conventions.md).
The math here takes and returns arrays; ``run_calibrate_rig`` does the I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

from . import formats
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
    dp, dr = np.empty(len(obs)), np.empty(len(obs))
    pred = {}
    for k, o in enumerate(obs):
        P = pred.get((o.cam, o.owner))
        if P is None:
            P = pred[(o.cam, o.owner)] = predicted_tag_pose(rig, mounts, o.cam, o.owner)
        dp[k] = np.linalg.norm(P[:3, 3] - o.T_cam_tag[:3, 3])
        dr[k] = 0.0 if o.position_only else np.radians(rotation_angle_deg(P[:3, :3], o.T_cam_tag[:3, :3]))
    return dp, dr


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

    def cost(x):
        dp, dr = inconsistency(rig_of(x), mounts, obs)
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

    def unpack(x):
        r = {"cam0": rig["cam0"]}
        for k, c in enumerate(free):
            r[c] = rig[c] @ _unpack(x[6 * k: 6 * k + 6])
        off = 6 * len(free)
        oc = {i: init_oc[i] @ _unpack(x[off + 6 * slot[i]: off + 6 * slot[i] + 6]) for i in instants}
        return r, oc

    # Residuals in batches (one projection per camera pair and per camera), in
    # the order of the observations: the loop version spent 60 s in numpy calls.
    pairs = sorted({(o.cam, o.owner) for o in obs})
    tag_groups = [(c, w, np.array([k for k, o in enumerate(obs) if (o.cam, o.owner) == (c, w)])) for c, w in pairs]
    measured = np.stack([o.corners for o in obs]) if obs else np.zeros((0, 4, 2))
    body_cams = sorted({b.cam for b in body})
    body_rows = {c: [k for k, b in enumerate(body) if b.cam == c] for c in body_cams}
    body_obj = {c: np.concatenate([body[k].object_points for k in body_rows[c]]) for c in body_cams}
    body_img = {c: np.concatenate([body[k].image_points for k in body_rows[c]]) for c in body_cams}
    body_inst = {c: np.concatenate([[body[k].instant] * len(body[k].object_points) for k in body_rows[c]]) for c in body_cams}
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
            Tc = invert(r[c])
            T = np.stack([Tc @ oc[i] for i in instants])[np.searchsorted(instants, body_inst[c])]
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
    res = least_squares(residuals, x0, jac_sparsity=S, loss="huber", f_scale=loss_scale_px, x_scale="jac", max_nfev=200)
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
    summary = body_detections = None
    if refine:
        from .localize import shared_body_views

        body, body_detections = shared_body_views(session, rig, progress)
        rig, summary = refine_rig(rig, mounts, cams, sizes, obs, body)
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
    result = RigResult(rig, residuals, obs, rejected, summary, body_detections)
    path = session.output / "rig.json"
    formats.write_rig_json(path, {n: (rig[n], None, residuals[n]) for n in cfg.external_cameras},
                           method="nelder-mead + bundle adjustment" if refine else "nelder-mead", refine=summary)
    result.outputs.append(path)
    return result
