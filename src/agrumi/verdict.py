"""A verdict per task: ``ok``, ``suspect`` or ``bad``, with its reasons, from the
session's internal consistency alone (a real session has no ground truth).

A wrong trajectory in a policy's training set is worse than a missing one,
so the verdict looks at every way the fused trajectory can be wrong without
saying so:

- **pose residuals**: each marker pose against the smoothed trajectory,
  normalised by both covariances (chi-square, 6 dof, when the model holds);
- **innovations**: each pose against what the forward filter predicted from
  the IMU and the poses before it;
- **coverage** by marker poses and the **longest gap** between them, and the
  fused position's standard deviation;
- **the on-board video**: the lag between its frame-to-frame roll and the
  trajectory's on the session clock (``flow``), which catches a trajectory in
  the wrong place in time; and the storage marker, fixed in the world, placed through the
  trajectory at every on-board sighting, which catches one in the wrong place;
- **the clocks**: an ambiguous or disagreeing clock (``clocksync``'s warnings).

Arrays in, a dict out: ``track`` reads and writes the files. The thresholds
are named below; docs/benchmarks.md measures how well they predict the true
error over the sweep's sessions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: a median normalised pose residual above these (chi-square per dof) is suspect / bad.
#: The median of chi-square(6)/6 is 0.89 when the model holds; over the sweep's
#: 100 tasks none within 5 mm of the truth had either median above 1.5, and
#: an 11 mm task (two clocks 5-7 ms off, nothing else out) sat at 2.0 / 2.7
RESIDUAL_SUSPECT, RESIDUAL_BAD = 1.6, 12.0
#: the share of task frames within 0.2 s of an accepted pose, below these
COVERAGE_SUSPECT, COVERAGE_BAD = 0.6, 0.3
#: the longest stretch without a pose (s), above these
GAP_SUSPECT_S, GAP_BAD_S = 1.0, 2.0
#: the largest fused position std (m), above these
POS_STD_SUSPECT_M, POS_STD_BAD_M = 0.005, 0.01
#: the lag between the video's roll and the trajectory's (s), above these: the
#: trajectory is in the wrong place in time (a wrong clock), which the
#: cameras and the IMU can agree on
LAG_SUSPECT_S, LAG_BAD_S = 0.004, 0.010
#: the lag is only measured in a task that rolls this fast (rms rad/s)
MIN_ROLL_RMS_RAD_S = 0.5
#: the storage marker's spread in the world through the trajectory (median m), above these
STORAGE_SUSPECT_M, STORAGE_BAD_M = 0.03, 0.06
#: fewer poses than this in a task: its residuals say nothing
MIN_TASK_POSES = 10
#: a camera's place in the rig (position 1-sigma, rig.json), when RIG_SHARE or
#: more of the task's poses come from it
#: (bad: a rig placed to +-12 mm or worse cannot be trusted to give a task
#: within 1 cm; paper seeds 103, 104 of the sweep: sigmas 15 and 13 mm, true
#: errors 25 and 42 mm, tasks 13-30 mm off with every other check fine)
RIG_STD_SUSPECT_M, RIG_STD_BAD_M = 0.008, 0.012
RIG_SHARE = 0.2


@dataclass(frozen=True)
class TaskEvidence:
    """What the verdict of one task is made from (all on the session clock)."""

    t_frames: np.ndarray  # (K,) the task's on-board frames
    pos_std_m: np.ndarray  # (K,)
    since_update_s: np.ndarray  # (K,)
    pose_chi2: np.ndarray  # (M,) each pose's residual against the smoother, chi-square per dof
    pose_nis: np.ndarray  # (M,) each pose's forward innovation, per dof
    video_roll_rad_s: np.ndarray | None = None  # (K,) the video's roll rate at each frame (NaN where none)
    traj_roll_rad_s: np.ndarray | None = None  # (K,) the trajectory's, between the same frames
    storage_world_m: np.ndarray | None = None  # (S,3) the storage marker through the trajectory
    rig_std_m: np.ndarray | None = None  # (M,) each pose's camera's place in the rig, position 1-sigma


def _grade(value: float, suspect: float, bad: float, above: bool = True) -> int:
    if not np.isfinite(value):
        return 2
    if above:
        return 2 if value > bad else 1 if value > suspect else 0
    return 2 if value < bad else 1 if value < suspect else 0


def task_verdict(ev: TaskEvidence, clock_warnings: list[str], storage_center: np.ndarray | None = None) -> dict:
    """``{"verdict", "reasons", "figures"}`` of one task. Each check grades 0
    (fine), 1 (suspect) or 2 (bad); the verdict is the worst, and the reasons
    are the checks that were not fine."""
    checks: list[tuple[int, str]] = []
    figures: dict[str, float | int | None] = {}
    n = len(ev.pose_chi2)
    figures["poses"] = n
    if n < MIN_TASK_POSES:
        checks.append((2, f"only {n} marker poses in the task"))
    else:
        med = float(np.median(ev.pose_chi2))
        figures["median_pose_chi2"] = med
        g = _grade(med, RESIDUAL_SUSPECT, RESIDUAL_BAD)
        if g:
            checks.append((g, f"the marker poses sit off the fused trajectory (median chi-square per dof {med:.1f})"))
        nis = ev.pose_nis[np.isfinite(ev.pose_nis)]
        if len(nis):
            figures["median_innovation_chi2"] = float(np.median(nis))
            g = _grade(figures["median_innovation_chi2"], RESIDUAL_SUSPECT, RESIDUAL_BAD)
            if g:
                checks.append((g, f"the IMU does not predict the poses (median innovation chi-square per dof "
                                  f"{figures['median_innovation_chi2']:.1f})"))
    cover = float(np.mean(ev.since_update_s < 0.2)) if len(ev.t_frames) else 0.0
    figures["coverage"] = cover
    g = _grade(cover, COVERAGE_SUSPECT, COVERAGE_BAD, above=False)
    if g:
        checks.append((g, f"only {cover:.0%} of its frames are within 0.2 s of a marker pose"))
    gap = _longest_gap(ev.t_frames, ev.since_update_s)
    figures["longest_gap_s"] = gap
    g = _grade(gap, GAP_SUSPECT_S, GAP_BAD_S)
    if g:
        checks.append((g, f"{gap:.1f} s without a marker pose"))
    std = float(np.nanmax(ev.pos_std_m)) if len(ev.pos_std_m) else np.inf
    figures["max_pos_std_m"] = std
    g = _grade(std, POS_STD_SUSPECT_M, POS_STD_BAD_M)
    if g:
        checks.append((g, f"position std up to {std * 1e3:.1f} mm"))
    if ev.video_roll_rad_s is not None:
        lag = video_lag(ev.t_frames, ev.video_roll_rad_s, ev.traj_roll_rad_s)
        if lag is not None:
            figures["video_lag_s"] = lag
            g = _grade(abs(lag), LAG_SUSPECT_S, LAG_BAD_S)
            if g:
                checks.append((g, f"the on-board video turns {lag * 1e3:+.1f} ms from the trajectory: its clock is off"))
    if ev.storage_world_m is not None and storage_center is not None and np.isfinite(ev.storage_world_m[:, 0]).sum() >= 5:
        sw = ev.storage_world_m[np.isfinite(ev.storage_world_m[:, 0])]
        d = float(np.median(np.linalg.norm(sw - storage_center, axis=1)))
        figures["storage_spread_m"] = d
        g = _grade(d, STORAGE_SUSPECT_M, STORAGE_BAD_M)
        if g:
            checks.append((g, f"the storage marker, placed through the trajectory, moves {d * 1e2:.1f} cm: "
                              "the trajectory is off where the gripper is over the crate"))
    if ev.rig_std_m is not None and len(ev.rig_std_m):
        # the rig's error is one offset for all of a camera's poses: the
        # filter does not average it down, so a task that leans on a camera
        # placed to +-10 mm cannot be better than that (quick seed 109 of the
        # varied simulator: 5 mm RMSE, cam1 placed to +-10 mm, every other
        # check fine). The rig's sigma errs large (benchmarks.md: true errors
        # 3-6 mm at sigmas of 5.5-7.3 mm), hence 8 mm.
        rs = float(np.percentile(ev.rig_std_m, 100 * (1 - RIG_SHARE)))
        figures["rig_std_m"] = rs
        g = _grade(rs, RIG_STD_SUSPECT_M, RIG_STD_BAD_M)
        if g:
            checks.append((g, f"{RIG_SHARE:.0%} or more of its poses come from a camera placed in the rig to "
                              f"+-{rs * 1e3:.1f} mm (1 sigma)"))
    for w in clock_warnings:
        checks.append((1, f"clock: {w}"))
    worst = max((g for g, _ in checks), default=0)
    return {"verdict": ("ok", "suspect", "bad")[worst], "reasons": [why for g, why in checks if g > 0], "figures": figures}


def _longest_gap(t: np.ndarray, since: np.ndarray) -> float:
    """The longest time (s) a task frame waits since the last pose (before the
    session's first pose, since its first frame)."""
    if not len(t):
        return np.inf
    return float(np.where(np.isfinite(since), since, t - t[0]).max())


def roll_rates(t_frames: np.ndarray, video_rotvec: np.ndarray, R_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K,) the video's roll rate (about the optical axis, rad/s; NaN where
    none) and the trajectory's between the same frames. Roll, as in
    ``clocksync``: translation shows up as pitch and yaw, never as roll."""
    from .fusion import so3_log

    rel = so3_log(np.einsum("nji,njk->nik", R_world_cam[:-1], R_world_cam[1:]))
    dt = np.diff(t_frames)
    video, traj = np.full(len(t_frames), np.nan), np.full(len(t_frames), np.nan)
    video[1:] = video_rotvec[1:, 2] / dt
    traj[1:] = rel[:, 2] / dt
    return video, traj


def video_lag(t: np.ndarray, video: np.ndarray, traj: np.ndarray, span_s: float = 0.1, step_s: float = 0.001) -> float | None:
    """The lag (s) that best lays the trajectory's roll rate onto the video's
    within a task: positive when the trajectory runs late. None when the task
    rolls too little to tell, or the best lag is at the edge of the search."""
    m = np.isfinite(video) & np.isfinite(traj)
    if m.sum() < 20 or np.sqrt(np.mean(traj[m] ** 2)) < MIN_ROLL_RMS_RAD_S:
        return None
    tm, v = t[m], video[m]
    grid = np.arange(-span_s, span_s + step_s / 2, step_s)
    cost = np.array([np.sum((v - np.interp(tm + d, tm, traj[m])) ** 2) for d in grid])
    k = int(np.argmin(cost))
    if k in (0, len(grid) - 1):
        return None
    a, b, c = cost[k - 1], cost[k], cost[k + 1]
    den = a - 2 * b + c
    return float(grid[k] + (0.5 * step_s * (a - c) / den if den > 0 else 0.0))


def storage_in_world(t_frames: np.ndarray, p: np.ndarray, R: np.ndarray, t_seen: np.ndarray,
                     x_cam_storage: np.ndarray) -> np.ndarray:
    """(S,3) the storage marker's centre in the world at each on-board sighting,
    through the trajectory at that frame (NaN for a sighting at no frame)."""
    k = np.clip(np.searchsorted(t_frames, t_seen - 1e-6), 0, len(t_frames) - 1)
    out = np.einsum("nij,nj->ni", R[k], x_cam_storage) + p[k]
    out[np.abs(t_frames[k] - t_seen) > 1e-6] = np.nan  # the sightings are on-board frames
    return out
