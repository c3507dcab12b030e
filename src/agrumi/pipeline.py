"""``demo``: simulate a session and run every pipeline stage on it.

Each later stage adds itself here; the CLI only prints what this returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .config import load_session
from .errors import InputError
from .formats import read_json
from .progress import ProgressFn, no_progress
from .sim.session import SimulationResult, simulate


@dataclass
class DemoResult:
    session: Path
    simulation: SimulationResult
    tasks: list[dict]
    stages: list[str] = field(default_factory=list)
    segments: object | None = None  # segment.SegmentResult
    segment_errors: str = ""
    rig_errors: str = ""
    localize_errors: str = ""
    #: {method: (position RMSE m, max m, rotation RMSE deg, max deg)}
    track_errors: dict = field(default_factory=dict)
    evaluation: object | None = None  # evaluate.EvaluationResult: per task


def _is_agrumi_session(path: Path) -> bool:
    y = path / "session.yaml"
    return y.is_file() and "written by agrumi" in y.read_text()[:400]


def run_demo(
    out_dir: str | Path = "agrumi-demo",
    preset: str = "paper",
    seed: int = 0,
    progress: ProgressFn = no_progress,
) -> DemoResult:
    """Simulate a ``preset`` session into ``out_dir`` and run the pipeline on it.

    A folder that already holds a simulated session is replaced; any other
    non-empty folder is left alone and reported."""
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not _is_agrumi_session(out):
        raise InputError(f"{out}: exists and does not hold an agrumi demo session; choose another folder")
    sim = simulate(out, preset, seed=seed, overwrite=True, progress=progress)
    session = load_session(out)
    stages = ["simulate", "load session"]
    gt = session.config.groundtruth
    tasks = read_json(session.path(gt.events))["tasks"] if gt and gt.events else []
    result = DemoResult(out, sim, tasks, stages)
    from .segment import run_segment

    result.segments = run_segment(out, progress=progress)
    stages.append("segment")
    found = result.segments.tasks
    if len(found) == len(tasks):
        d_start = max(abs(f.start_frame - t["start_frame"]) for f, t in zip(found, tasks))
        d_end = max(abs(f.end_frame - t["end_frame"]) for f, t in zip(found, tasks))
        result.segment_errors = f"{len(found)} of {len(tasks)} tasks found, boundaries within {max(d_start, d_end)} frames"
    else:
        result.segment_errors = f"{len(found)} tasks found, {len(tasks)} in the ground truth"
    from .localize import run_localize
    from .rig import run_calibrate_rig

    rig = run_calibrate_rig(out, refine=True, progress=progress)
    stages.append("calibrate-rig --refine")
    loc = run_localize(out, progress=progress, detections=rig.body_detections)
    stages.append("localize")
    if gt and gt.rig and gt.trajectory:
        result.rig_errors, result.localize_errors = _trajectory_errors(session, rig.rig, loc)
    from .track import (
        METHODS,
        estimate_offsets,
        load_track_inputs,
        track_with,
        write_track_outputs,
    )

    # every method on the same inputs and clock offsets; the default one's files are written
    inputs = load_track_inputs(out)
    offsets = estimate_offsets(inputs)
    for k, method in enumerate(METHODS):
        progress("track", k, len(METHODS))
        tr = track_with(inputs, offsets, method)
        if method == "smoother":
            tr.outputs = write_track_outputs(inputs.session, tr)
        if gt and gt.trajectory:
            result.track_errors[method] = track_errors(session, tr)
    progress("track", len(METHODS), len(METHODS))
    stages.append("track")
    if gt and gt.trajectory:
        from .evaluate import run_evaluate

        result.evaluation = run_evaluate(out, progress=progress)
        stages.append("evaluate")
    return result


def track_errors(session, tr) -> tuple[float, float, float, float]:
    """Position RMSE and max (m), rotation RMSE and max (deg) of a track against
    the ground truth, in the world frame with no alignment."""
    import numpy as np

    from .evaluation import trajectory_errors
    from .formats import read_tum

    t, xyz, q = read_tum(session.path(session.config.groundtruth.trajectory))
    ep, er, _, _ = trajectory_errors(tr.t, tr.T_world_cam, t, xyz, q)
    return float(np.sqrt(np.mean(ep ** 2))), float(ep.max()), float(np.sqrt(np.mean(er ** 2))), float(er.max())


def _trajectory_errors(session, rig: dict, loc) -> tuple[str, str]:
    import numpy as np

    from .evaluation import rig_errors, trajectory_errors
    from .formats import read_rig_json, read_tum

    truth = read_rig_json(session.path(session.config.groundtruth.rig))
    errs = rig_errors(rig, {n: T for n, (T, _) in truth.items()})
    rig_txt = ", ".join(f"{n} {dp * 1e3:.1f} mm / {dr:.2f} deg" for n, (dp, dr) in errs.items() if n != "cam0")
    t, xyz, q = read_tum(session.path(session.config.groundtruth.trajectory))
    ep, er = [], []
    for cam in loc.rows:
        tc, T, *_ = loc.posed(cam, min_markers=2)
        if len(tc):
            a, b, _, _ = trajectory_errors(tc + truth[cam][1], T, t, xyz, q)
            ep.append(a)
            er.append(b)
    if not ep:
        return rig_txt, "no frame with two or more body markers"
    ep, er = np.concatenate(ep), np.concatenate(er)
    return rig_txt, f"median {np.median(ep) * 1e3:.1f} mm / {np.median(er):.2f} deg over {len(ep)} frames with >= 2 body markers"
