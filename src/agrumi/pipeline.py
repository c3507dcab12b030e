"""``demo``: simulate a session, run the pipeline on it (``stages.STAGES``, as
``agrumi run`` does), then compare with the ground truth, every fusion
method included. The CLI only prints what this returns.
"""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from .config import load_session
from .errors import InputError
from .io import read_json
from .progress import ProgressFn, no_progress
from .sim.session import SimulationResult, reusable_session, simulate


@dataclass
class DemoResult:
    session: Path
    simulation: SimulationResult
    tasks: list[dict]
    stages: list[str] = field(default_factory=list)
    segment_errors: str = ""
    rig_errors: str = ""
    localize_errors: str = ""
    #: {method: (position RMSE m, max m, rotation RMSE deg, max deg)}
    track_errors: dict = field(default_factory=dict)
    #: [(step, wall s, CPU s)] in the order run; CPU includes finished worker processes
    timings: list[tuple[str, float, float]] = field(default_factory=list)
    #: with slam: {mode: slam.SlamResult}, or {mode: the one-line error} when ORB-SLAM3 died
    slam: dict = field(default_factory=dict)
    #: {stage: what its run_* returned}, for the stages that ran
    stage_results: dict = field(default_factory=dict)

    @property
    def segments(self):  # segment.SegmentResult, or None
        return self.stage_results.get("segment")

    @property
    def evaluation(self):  # evaluate.EvaluationResult (per task), or None
        return self.stage_results.get("evaluate")


def _cpu_s() -> float:
    """CPU seconds of this process and of its children that have ended (the
    stages' worker pools end with their stage)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@contextmanager
def timed(step: str, timings: list[tuple[str, float, float]]):
    """Append (step, wall s, CPU s) of the block to ``timings``."""
    w, c = time.perf_counter(), _cpu_s()
    try:
        yield
    finally:
        timings.append((step, time.perf_counter() - w, _cpu_s() - c))


def _is_agrumi_session(path: Path) -> bool:
    y = path / "session.yaml"
    return y.is_file() and "written by agrumi" in y.read_text()[:400]


def run_demo(
    out_dir: str | Path = "agrumi-demo",
    preset: str = "paper",
    seed: int = 0,
    slam: bool = False,
    progress: ProgressFn = no_progress,
    scene: dict | None = None,
    slam_pace: float | None = None,
    fresh: bool = False,
) -> DemoResult:
    """Simulate a ``preset`` session into ``out_dir`` and run the pipeline on it.
    With ``slam``, ORB-SLAM3 in both modes too (``agrumi slam``, the optional
    extra), then ``evaluate`` again to compare it per task; ``slam_pace`` is
    its ``pace`` (None: agrumi slam's default). ``scene``: the simulator's
    scene options (``wind``, ``repeating_foliage``).

    A folder that already holds the session these arguments make, untouched
    (sim.session.reusable_session), is reused instead of rendered again,
    unless ``fresh``: its output/ is emptied and every stage runs again. A
    folder that holds another simulated session is replaced; any other
    non-empty folder is left alone and reported."""
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not _is_agrumi_session(out):
        raise InputError(f"{out}: exists and does not hold an agrumi demo session; choose another folder")
    from .compiled import start_background_warm_up

    start_background_warm_up()  # numba's first compile, on whatever core the stages leave idle
    timings: list[tuple[str, float, float]] = []
    with timed("simulate: reused", timings):  # hashing what is there: well under a second
        sim = None if fresh else reusable_session(out, preset, seed, **(scene or {}))
    stages = ["simulate (reused)" if sim else "simulate", "load session"]
    if sim is not None:
        # what an earlier run left (an ORB-SLAM3 run, an export) goes, as it
        # would with a new render: the demo's outputs are a fresh demo's
        import shutil

        shutil.rmtree(out / "output", ignore_errors=True)
        (out / "output").mkdir()
    else:
        timings.pop()
        with timed("simulate", timings):
            sim = simulate(out, preset, seed=seed, overwrite=True, progress=progress, **(scene or {}))
    session = load_session(out)
    gt = session.config.groundtruth
    tasks = read_json(session.path(gt.events))["tasks"] if gt and gt.events else []
    result = DemoResult(out, sim, tasks, stages, timings=timings)
    # the pipeline as 'agrumi run' runs it (stages.STAGES), each stage recorded
    from .stages import ORDER, handed_over, run_if_needed

    results = {}
    for name in ORDER:
        with timed(name, timings):
            r, skipped, _ = run_if_needed(name, out, force=True, progress=progress, handover=handed_over(name, results))
        if skipped is None:
            results[name] = r
            stages.append(name)
        else:
            timings.pop()
    if slam and "track" in results:
        from .errors import AgrumiError
        from .slam import MODES, demo_vocabulary, run_slam

        with timed("slam: vocabulary", timings):
            voc = demo_vocabulary(seed, progress)
        for mode in MODES:
            with timed(f"slam {mode}", timings):
                try:
                    result.slam[mode] = run_slam(out, mode=mode, vocabulary=voc, progress=progress,
                                                 **({} if slam_pace is None else {"pace": slam_pace}))
                except AgrumiError as e:  # a crash is a result of the comparison, not the end of the demo
                    result.slam[mode] = str(e)
            stages.append(f"slam {mode}")
        if "evaluate" in results:
            with timed("evaluate with ORB-SLAM3", timings):
                results["evaluate"], _, _ = run_if_needed("evaluate", out, force=True, progress=progress)
    result.stage_results = results
    found = result.segments.tasks
    if len(found) == len(tasks):
        d_start = max(abs(f.start_frame - t["start_frame"]) for f, t in zip(found, tasks))
        d_end = max(abs(f.end_frame - t["end_frame"]) for f, t in zip(found, tasks))
        result.segment_errors = f"{len(found)} of {len(tasks)} tasks found, boundaries within {max(d_start, d_end)} frames"
    else:
        result.segment_errors = f"{len(found)} tasks found, {len(tasks)} in the ground truth"
    if "localize" in results and gt and gt.rig and gt.trajectory:
        result.rig_errors, result.localize_errors = _trajectory_errors(session, results["calibrate-rig"].rig, results["localize"])
    if "track" in results and gt and gt.trajectory:
        # the comparison: every method on the same inputs and clock offsets as the pipeline's track
        from .track import METHODS, session_inputs, track_with

        with timed("compare methods", timings):
            inputs, offsets = session_inputs(session)  # track's clock offsets, not a second search
            for k, method in enumerate(METHODS):
                progress("compare methods", k, len(METHODS))
                result.track_errors[method] = track_errors(session, results["track"] if method == "smoother" else
                                                           track_with(inputs, offsets, method))
            progress("compare methods", len(METHODS), len(METHODS))
    return result


def track_errors(session, tr) -> tuple[float, float, float, float]:
    """Position RMSE and max (m), rotation RMSE and max (deg) of a track against
    the ground truth, in the world frame with no alignment."""
    import numpy as np

    from .evaluation import trajectory_errors
    from .io import read_tum

    t, xyz, q = read_tum(session.path(session.config.groundtruth.trajectory))
    ep, er, _, _ = trajectory_errors(tr.t, tr.T_world_cam, t, xyz, q)
    return float(np.sqrt(np.mean(ep ** 2))), float(ep.max()), float(np.sqrt(np.mean(er ** 2))), float(er.max())


def _trajectory_errors(session, rig: dict, loc) -> tuple[str, str]:
    import numpy as np

    from .evaluation import rig_errors, trajectory_errors
    from .io import read_rig_json, read_tum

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


def printable_markers(session_path: str | Path | None = None, notes: list[str] | None = None) -> list[tuple[object, float, str]]:
    """Every marker of a session (or, without one, of the simulator's layout,
    UMI's ids and sizes) as (image, edge in mm, label): fingers, body cube
    and lateral markers, the storage marker and each external camera's tag.
    Only the ids and sizes must be filled in: a marker whose id or size is
    still a placeholder is left out, with a line in ``notes``."""
    from .markers import apriltag_image, aruco_marker_image

    if session_path is not None:
        s = load_session(session_path, needs="markers")
        c, ph = s.config, set(s.placeholders)
        known = lambda where: not ({f"{where}.id", f"{where}.size_m"} & ph)  # noqa: E731
        d = c.gripper.dictionary
        aruco = [(c.gripper.left_finger, "left finger", "gripper.left_finger"),
                 (c.gripper.right_finger, "right finger", "gripper.right_finger")]
        aruco += [(m, m.group, f"gripper.body_markers.{k}") for k, m in enumerate(c.gripper.body_markers)]
        aruco.append((c.storage_marker, "storage", "storage_marker"))
        tags = [(cam.tag.id, cam.tag.size_m, name, f"external_cameras.{name}.tag") for name, cam in c.external_cameras.items()]
        left = [f"{where} ({label})" for _, label, where in aruco if not known(where)]
        left += [f"the tag under {name} ({where})" for _, _, name, where in tags if not known(where)]
        aruco = [x for x in aruco if known(x[2])]
        tags = [x for x in tags if known(x[3])]
        if notes is not None:
            notes += [f"Not printed: {x}: its id or size is still a placeholder in session.yaml" for x in left]
    else:
        from .config import Gripper, Marker
        from .sim import scene

        g = Gripper(tcp_offset_m=(0.0, 0.0, 0.0))
        d = g.dictionary
        aruco = [(g.left_finger, "left finger", ""), (g.right_finger, "right finger", "")]
        aruco += [(Marker(id=m.id, size_m=m.size), m.group, "") for m in scene.body_markers()]
        aruco.append((Marker(id=scene.STORAGE_ID, size_m=scene.STORAGE_SIZE), "storage", ""))
        tags = [(k, scene.TAG_SIZE, f"cam{k}", "") for k in range(2)]  # the simulator's: tag k under camera k
    # two lines, so a small marker's cell stays narrow
    items = [(aruco_marker_image(d, m.id, 24), m.size_m * 1e3, f"{d} id {m.id},\n{label}, {m.size_m * 1e3:g} mm")
             for m, label, _ in aruco]
    items += [(apriltag_image(i, 24), s * 1e3, f"tag36h11 id {i},\nunder {name}, {s * 1e3:g} mm") for i, s, name, _ in tags]
    return items


def run_markers(out_pdf: str | Path, session_path: str | Path | None = None, progress: ProgressFn = no_progress,
                notes: list[str] | None = None) -> int:
    """``agrumi markers --pdf``: printable sheets at true size; returns the page
    count. Markers left out (placeholders) are named on the first page and in ``notes``."""
    from .io import check_can_write
    from .plots import marker_sheets

    check_can_write(out_pdf, "marker PDF")
    progress("markers", 0, 1)
    left_out: list[str] = []
    items = printable_markers(session_path, left_out)
    # small markers first: they share the first sheets, the big ones follow
    n = marker_sheets(Path(out_pdf), sorted(items, key=lambda x: x[1]), title="agrumi markers", notes=left_out)
    if notes is not None:
        notes += left_out
    progress("markers", 1, 1)
    return n
