"""``agrumi evaluate`` and ``agrumi ape``: trajectories against a reference, per
task and over the session (``evaluation`` does the math, ``agrumi.io`` reads the
files, ``plots`` draws the figures).

The reference is motion capture or the simulator's ground truth; the
estimates are every ``agrumi track`` method, UMI's ORB-SLAM3
``camera_trajectory.csv`` and any other trajectory file. agrumi's own
estimates are in the world frame, so they are compared with no alignment; a
SLAM trajectory has a world of its own, so it is aligned (SE(3), or Sim(3)
for monocular SLAM).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from . import io
from .errors import InputError
from .evaluation import (
    ape,
    associate,
    estimate_hand_eye,
    estimate_offset,
    interpolate_poses,
    rpe,
)
from .progress import ProgressFn, no_progress


@dataclass(frozen=True)
class Trajectory:
    t: np.ndarray
    p: np.ndarray
    R: np.ndarray

    @classmethod
    def from_quat(cls, t, xyz, q) -> "Trajectory":
        order = np.argsort(t, kind="stable")
        return cls(np.asarray(t, float)[order], np.asarray(xyz, float)[order], Rotation.from_quat(np.asarray(q)[order]).as_matrix())


def read(path: str | Path, fmt: str = "tum", body: str | None = None) -> Trajectory:
    return Trajectory.from_quat(*io.read_trajectory(path, fmt, body))


def hand_eye(traj: Trajectory, T_body_cam: np.ndarray | None) -> Trajectory:
    """The reference's rigid body moved to the estimated frame: T_world_cam =
    T_world_body T_body_cam (mocap markers sit on the gripper, not on the camera)."""
    if T_body_cam is None:
        return traj
    return Trajectory(traj.t, traj.p + np.einsum("nij,j->ni", traj.R, T_body_cam[:3, 3]), traj.R @ T_body_cam[:3, :3])


def compare(ref: Trajectory, est: Trajectory, alignment: str = "se3", max_diff: float = 0.01, offset: float = 0.0,
            interpolate: bool = False, rpe_delta_s: float = 1.0) -> dict:
    """APE (and RPE over ``rpe_delta_s``) of ``est`` against ``ref``; ``offset`` is
    added to the estimate's times. ``interpolate`` reads the reference at the
    estimate's instants instead of taking the nearest reference pose."""
    te = est.t + offset
    if interpolate:
        # the reference read at the estimate's instants, where a reference pose is within max_diff
        xyz_q = (ref.t, ref.p, Rotation.from_matrix(ref.R).as_quat())
        p_ref, R_ref, inside = interpolate_poses(te, *xyz_q)
        k = np.clip(np.searchsorted(ref.t, te), 1, len(ref.t) - 1)
        near = np.minimum(np.abs(te - ref.t[k - 1]), np.abs(ref.t[k] - te))
        j = np.flatnonzero(inside & (near <= max_diff))
        i_t, p_ref, R_ref = te[j], p_ref[j], R_ref[j]
    else:
        i, j = associate(ref.t, est.t, max_diff, offset)
        i_t, p_ref, R_ref = ref.t[i], ref.p[i], ref.R[i]
    if len(j) < 3:
        raise InputError(f"only {len(j)} poses of the estimate match the reference in time (max difference "
                         f"{max_diff:g} s, offset {offset:g} s); check the clocks or pass --offset")
    res = ape(p_ref, R_ref, est.p[j], est.R[j], alignment)
    res.update(t=i_t, est_index=j, p_ref=p_ref, R_ref=R_ref, offset_s=offset)
    try:
        res["rpe"] = rpe(i_t, p_ref, R_ref, res["p_aligned"], res["R_aligned"], rpe_delta_s)
    except InputError:
        res["rpe"] = None  # too short for the RPE
    return res


def summary(res: dict, mask: np.ndarray | None = None) -> dict:
    """The statistics of ``compare``'s errors, over all poses or a subset."""
    from .evaluation import error_stats

    m = np.ones(len(res["t"]), bool) if mask is None else mask
    if not m.any():
        return {"n": 0}
    out = {"translation_m": error_stats(res["translation_m"][m]), "rotation_deg": error_stats(res["rotation_deg"][m])}
    r = res.get("rpe")
    if r is not None:
        mr = np.isin(r["t"], res["t"][m])  # the pairs that start inside the subset
        if mr.any():
            out["rpe_1s"] = {"translation_m": error_stats(r["translation_m"][mr]), "rotation_deg": error_stats(r["rotation_deg"][mr])}
    return out


# -- agrumi ape -------------------------------------------------------------------------
def run_ape(ref_path: str | Path, est_path: str | Path, *, ref_format: str = "tum", est_format: str | None = None,
            alignment: str = "se3", max_diff: float = 0.01, offset: float | None = 0.0, body: str | None = None,
            sync: str = "nearest", json_path: str | Path | None = None, progress: ProgressFn = no_progress) -> dict:
    """Absolute pose error of one trajectory file against another, evo's way
    (nearest timestamps within ``max_diff``, Umeyama alignment); ``sync``
    "interpolate" reads the reference at the estimate's instants instead.
    ``offset`` None estimates it from the angular speeds."""
    if sync not in ("nearest", "interpolate"):
        raise InputError(f"--sync: '{sync}' is not one of nearest, interpolate")
    progress("ape", 0, 2)
    if json_path is not None:
        io.check_can_write(json_path, "JSON report")
    ref = read(ref_path, ref_format, body)
    est = read(est_path, est_format or ref_format, body)
    if offset is None:
        offset = estimate_offset(ref.t, ref.R, est.t, est.R)
    res = compare(ref, est, alignment, max_diff, offset, interpolate=sync == "interpolate")
    progress("ape", 1, 2)
    out = {"reference": str(ref_path), "estimate": str(est_path), "alignment": alignment, "sync": sync, "max_diff_s": max_diff,
           "offset_s": offset, "matched": int(len(res["t"])), "reference_poses": int(len(ref.t)), "estimate_poses": int(len(est.t)),
           "scale": res["alignment"]["scale"], **summary(res)}
    if json_path is not None:
        io.write_json(json_path, out)
    progress("ape", 2, 2)
    return out


# -- agrumi evaluate ----------------------------------------------------------------------
@dataclass
class EvaluationResult:
    methods: dict = field(default_factory=dict)  # name -> {"session": summary, "tasks": [summary], "alignment", ...}
    tasks: list = field(default_factory=list)
    series: dict = field(default_factory=dict)  # name -> compare() result, for the figures
    outputs: list[Path] = field(default_factory=list)


def session_estimates(session) -> dict[str, Trajectory]:
    """Every ``agrumi track`` method on the session, at every on-board frame
    (the same inputs and clock offsets for all)."""
    from .track import METHODS, session_inputs, track_with

    inputs, offsets = session_inputs(session)
    out = {}
    for m in METHODS:
        r = track_with(inputs, offsets, m)
        keep = ~r.lost
        out[m] = Trajectory(r.t[keep], r.T_world_cam[keep, :3, 3], r.T_world_cam[keep, :3, :3])
    return out


def agrumi_slam_runs(session) -> list[tuple[str, Trajectory | None, dict, str]]:
    """``agrumi slam``'s trajectories of the session, one per mode it was run in:
    (name, tracked poses or None where it tracked too few to align, every
    frame's row, mode). Times on the session clock."""
    from .slam import finished_runs, output_folder

    runs = []
    for mode in finished_runs(session.output):
        d = session.output / output_folder(mode)
        frames = io.read_umi_camera_trajectory(d / "camera_trajectory.csv")
        traj = read(d / "camera_trajectory.csv", "umi") if (~frames["is_lost"]).sum() >= 3 else None
        runs.append((f"orbslam3-{mode}", traj, frames, mode))
    return runs


def tracked_fraction(run: dict, task: dict) -> float:
    """The fraction of a task's frames ORB-SLAM3 tracked (``run``: its frames and clock offset)."""
    f = run["frames"]
    t = f["timestamp"] + run["offset"]
    inside = (t >= task["start_time"]) & (t <= task["end_time"])
    return float((~f["is_lost"][inside]).mean()) if inside.any() else 0.0


def slam_task_figures(ref: Trajectory, est: Trajectory, run: dict, task: dict, max_diff: float) -> dict:
    """The paper's per-task figures for ORB-SLAM3: the fraction of the task's
    frames it tracked, and its ATE with the task aligned on its own, rigidly
    (SE(3)) and with a scale (Sim(3)), as UMI uses one map per demonstration."""
    out = {"tracked_fraction": tracked_fraction(run, task)}
    m = (est.t + run["offset"] >= task["start_time"]) & (est.t + run["offset"] <= task["end_time"])
    sub = Trajectory(est.t[m], est.p[m], est.R[m])
    for al in ("se3", "sim3"):
        try:
            r = compare(ref, sub, al, max_diff, run["offset"], interpolate=True)
        except InputError:
            out[f"task_aligned_{al}"] = {"n": 0}
            continue
        out[f"task_aligned_{al}"] = {"n": int(len(r["t"])), "scale": r["alignment"]["scale"], **summary(r)}
    return out


def run_evaluate(session_path: str | Path, *, gt: str | Path | None = None, gt_format: str = "tum", gt_body: str | None = None,
                 T_body_cam: np.ndarray | str | None = None, gt_offset: float = 0.0, orbslam: str | Path | None = None,
                 orbslam_offset: float | None = 0.0, estimates: dict[str, tuple[str, str]] | None = None,
                 alignment: str = "se3", max_diff: float = 0.01, progress: ProgressFn = no_progress) -> EvaluationResult:
    """Every method per task and over the session against the reference, into
    ``output/evaluation.json`` and ``output/figures/``.

    ``gt`` defaults to the session's ground truth; ``gt_offset`` is added to
    its times to put it on the session clock. ``orbslam`` is UMI's
    camera_trajectory.csv of the on-board video (``orbslam_offset`` None
    estimates its offset). ``estimates`` maps a name to (file, format). agrumi's
    own methods are compared with no alignment; the others with ``alignment``.
    ``T_body_cam`` is the on-board camera in the reference's rigid body (mocap
    markers on the gripper), or "estimate" (hand-eye, against the first of
    agrumi's methods)."""
    from .config import load_session
    from .plots import plot_errors_over_time, plot_task_trajectories

    session = load_session(session_path)
    io.check_can_write(session.output, "output", folder=True)
    seg_path = session.output / "segments.json"
    if not seg_path.is_file():
        raise InputError(f"{seg_path}: no task samples (run 'agrumi segment {session.root}' first)")
    tasks = io.read_segments(seg_path)["tasks"]
    if gt is None:
        gcfg = session.config.groundtruth
        if gcfg is None or not gcfg.trajectory:
            raise InputError(f"{session.root / 'session.yaml'}: no groundtruth.trajectory; give --gt (a motion-capture file)")
        gt = session.path(gcfg.trajectory)
    raw = read(gt, gt_format, gt_body)
    raw = Trajectory(raw.t + gt_offset, raw.p, raw.R)
    progress("evaluate", 0, 3)
    candidates: dict[str, tuple[Trajectory, str, float]] = {}
    # agrumi slam's own runs count as a trajectory: a session with no external
    # cameras can still compare ORB-SLAM3 with the motion capture
    own_slam = agrumi_slam_runs(session) if orbslam is None else []
    if (session.output / "marker_poses.csv").is_file():
        for name, tr in session_estimates(session).items():
            candidates[name] = (tr, "none", 0.0)
    elif (session.output / "trajectory.tum").is_file():
        candidates["trajectory.tum"] = (read(session.output / "trajectory.tum"), "none", 0.0)
    elif orbslam is None and not estimates and not own_slam:
        raise InputError(f"{session.output}: no trajectory (run 'agrumi localize' and 'agrumi track' first, "
                         "or 'agrumi slam', or give --orbslam / --estimate)")
    slam_runs: dict[str, dict] = {}  # ORB-SLAM3 candidates: their frames (tracked or not) for the per-task figures
    if orbslam is not None:
        o = read(orbslam, "umi")
        off = estimate_offset(raw.t, raw.R, o.t, o.R) if orbslam_offset is None else orbslam_offset
        candidates["orbslam3"] = (o, alignment, off)
        slam_runs["orbslam3"] = {"frames": io.read_umi_camera_trajectory(orbslam), "offset": off}
    untracked: dict[str, tuple[str, dict]] = {}  # ORB-SLAM3 runs that tracked too few frames to align
    for name, traj, frames, mode in own_slam:
        # a monocular map has no scale: only a similarity can align it
        al = "sim3" if mode == "mono" else ("se3" if alignment == "none" else alignment)
        run = {"frames": frames, "offset": 0.0, "mode": mode}
        if traj is None:
            untracked[name] = (al, run)
        else:
            candidates[name] = (traj, al, 0.0)
            slam_runs[name] = run
    for name, (path, fmt) in (estimates or {}).items():
        candidates[name] = (read(path, fmt), alignment, 0.0)
    estimated_hand_eye = isinstance(T_body_cam, str)
    if estimated_hand_eye:
        if T_body_cam != "estimate":
            raise InputError(f"--hand-eye: expected x,y,z,qx,qy,qz,qw or 'estimate', got '{T_body_cam}'")
        first = next(iter(candidates.values()))[0]
        i, j = associate(raw.t, first.t, max_diff)
        T_body_cam = estimate_hand_eye(raw.p[i], raw.R[i], first.p[j], first.R[j])
    ref = hand_eye(raw, T_body_cam)
    progress("evaluate", 1, 3)
    result = EvaluationResult(tasks=[{k: t[k] for k in ("index", "start_time", "end_time", "complete")} for t in tasks])
    for name, (tr, al, off) in candidates.items():
        # agrumi's outputs sit at the frames, the ground truth too: interpolating the reference is exact there
        res = compare(ref, tr, al, max_diff, off, interpolate=(al == "none"))
        per_task = [summary(res, (res["t"] >= t["start_time"]) & (res["t"] <= t["end_time"])) for t in tasks]
        if name in slam_runs:
            for t, st in zip(tasks, per_task):
                st.update(slam_task_figures(ref, tr, slam_runs[name], t, max_diff))
        result.methods[name] = {"alignment": al, "offset_s": off, "scale": res["alignment"]["scale"], "session": summary(res),
                                "tasks": per_task}
        result.series[name] = res
    for name, (al, run) in untracked.items():
        # ORB-SLAM3 ran and lost (nearly) every frame: that is its result in the
        # comparison, shown per task, not left out of it
        result.methods[name] = {"alignment": al, "offset_s": 0.0, "scale": None, "session": {"n": 0},
                                "tasks": [{"n": 0, "tracked_fraction": tracked_fraction(run, t), "task_aligned_se3": {"n": 0},
                                           "task_aligned_sim3": {"n": 0}} for t in tasks]}
    progress("evaluate", 2, 3)
    with io.staged_outputs(session.output, "evaluate", owned=("evaluation.json", "figures")) as stage:
        figs = stage / "figures"
        figs.mkdir()
        paths = [stage / "evaluation.json", figs / "trajectories.png", figs / "errors.png"]
        he = None if T_body_cam is None else {"T_body_cam": T_body_cam, "estimated": estimated_hand_eye}
        io.write_json(paths[0], {"reference": str(gt), "hand_eye": he, "tasks": result.tasks, "methods": result.methods})
        plot_task_trajectories(paths[1], ref, result.series, tasks)
        plot_errors_over_time(paths[2], result.series, tasks)
    result.outputs = io.final_paths(stage, session.output, paths)
    progress("evaluate", 3, 3)
    return result


def markdown_table(result: EvaluationResult) -> str:
    """Per method, per task and over the session: ATE RMSE / median / max (mm),
    rotation RMSE (deg), RPE over 1 s RMSE (mm)."""
    lines = ["| method | task | ATE RMSE (mm) | mean (mm) | median (mm) | max (mm) | rotation RMSE (deg) | RPE 1 s (mm) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, m in result.methods.items():
        for label, s in [(str(t["index"]), s) for t, s in zip(result.tasks, m["tasks"])] + [("all", m["session"])]:
            if s.get("n") == 0:
                lines.append(f"| {name} | {label} | - | - | - | - | - | - |")
                continue
            tr, rr = s["translation_m"], s["rotation_deg"]
            rp = f"{s['rpe_1s']['translation_m']['rmse'] * 1e3:.1f}" if "rpe_1s" in s else "-"
            lines.append(f"| {name} | {label} | {tr['rmse'] * 1e3:.1f} | {tr['mean'] * 1e3:.1f} | {tr['median'] * 1e3:.1f} | "
                         f"{tr['max'] * 1e3:.1f} | {rr['rmse']:.2f} | {rp} |")
    slam = {n: m for n, m in result.methods.items() if any("tracked_fraction" in t for t in m["tasks"])}
    if slam:
        # the paper's ORB-SLAM3 figures: each task aligned on its own, as UMI uses one map per demonstration
        lines += ["", "| method | task | frames tracked | ATE SE(3) RMSE (mm) | ATE Sim(3) RMSE (mm) | scale | rotation RMSE, Sim(3) (deg) |",
                  "|---|---|---|---|---|---|---|"]
        for name, m in slam.items():
            for t, s in zip(result.tasks, m["tasks"]):
                se3, sim3 = s.get("task_aligned_se3", {}), s.get("task_aligned_sim3", {})

                def mm(x: dict) -> str:
                    return f"{x['translation_m']['rmse'] * 1e3:.1f}" if x.get("n") else "-"

                lines.append(f"| {name} | {t['index']} | {s['tracked_fraction']:.0%} | {mm(se3)} | {mm(sim3)} | "
                             + (f"{sim3['scale']:.3f} | {sim3['rotation_deg']['rmse']:.2f} |" if sim3.get("n") else "- | - |"))
    return "\n".join(lines)
