"""The pipeline, defined once: each stage's name, the stages it follows, the
files it reads and writes, the session.yaml fields it reads, its parameters and
its function. ``agrumi run``, ``agrumi demo`` and the single-stage commands all
use it.

Each stage that completes writes ``output/records/<stage>.json``: the agrumi
version, its parameters, and the sha256 of its inputs (the session.yaml fields
it reads, the media and calibration files, the earlier stages' outputs) and
of its outputs. A stage is up to date when its record matches what is on disk
now; ``agrumi run`` skips it then. A stage whose inputs are missing, or were
written by a stage that is itself out of date, refuses to run and names the
stage to run first.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from . import __version__, io
from .config import Session, load_session
from .errors import InputError
from .progress import ProgressFn, no_progress

RECORDS = "records"


@dataclass(frozen=True)
class Stage:
    name: str
    after: tuple[str, ...]  # the stages whose outputs it reads
    reads: tuple[str, ...]  # files of output/ it reads (the earlier stages')
    optional_reads: tuple[str, ...]  # ... when they are there
    writes: tuple[str, ...]  # its files in output/ (folders end in /)
    fields: tuple[str, ...]  # dotted session.yaml prefixes it reads
    media: Callable[[Session], list[Path]]  # its files outside output/
    applies: Callable[[Session, dict], tuple[bool, str]]  # (runs?, why not), given its parameters
    run: Callable[..., Any]  # run(session_path, progress=..., **params)
    #: agrumi run's parameters; their keys are what a record compares (a
    #: command's other options, such as segment --clips, do not change the outputs it records)
    params: dict = field(default_factory=dict)
    #: files of output/ it reads only when the session has a rig (two or more
    #: external cameras): an on-board-only session has no track to read
    rig_reads: tuple[str, ...] = ()

    def required(self, session: Session) -> tuple[str, ...]:
        """The files of output/ it needs on this session."""
        return self.reads + (self.rig_reads if _has_rig(session)[0] else ())

    def recorded(self, params: dict) -> dict:
        return _jsonable({k: params.get(k, v) for k, v in self.params.items()})


def _onboard_media(s: Session) -> list[Path]:
    o = s.config.onboard
    paths = [s.path(o.video), s.path(o.intrinsics)]
    if o.gripper_calibration:
        paths.append(s.path(o.gripper_calibration))
    return paths


def _external_media(s: Session) -> list[Path]:
    return [s.path(p) for c in s.config.external_cameras.values() for p in (c.video, c.intrinsics)]


def _imu_media(s: Session) -> list[Path]:
    imu = s.config.onboard.imu
    return [s.path(imu.path)] if imu.path else []


def _groundtruth_media(s: Session) -> list[Path]:
    gt = s.config.groundtruth
    return [s.path(gt.trajectory)] if gt and gt.trajectory else []


def _always(s: Session, params: dict | None = None) -> tuple[bool, str]:
    return True, ""


def _has_rig(s: Session, params: dict | None = None) -> tuple[bool, str]:
    n = len(s.config.external_cameras)
    return (n >= 2, f"on-board only ({n} external camera{'s' * (n != 1)}): no rig, marker poses or trajectory")


#: agrumi slam's trajectories, which evaluate compares when they are there
SLAM_TRAJECTORIES = ("slam-mono/camera_trajectory.csv", "slam-mono-inertial/camera_trajectory.csv")


def _can_evaluate(s: Session, params: dict | None = None) -> tuple[bool, str]:
    """A reference (the ground truth, or --gt) and something to compare with
    it: the track of a session with a rig, or, on board only, agrumi slam's
    runs or a trajectory given (--orbslam, --estimate)."""
    params = params or {}
    gt = s.config.groundtruth
    if not (params.get("gt") or (gt and gt.trajectory)):
        return False, "no ground truth or motion capture to evaluate against (give --gt)"
    from .slam import finished_runs  # what evaluate itself picks up (evaluate.agrumi_slam_runs)

    if _has_rig(s)[0] or params.get("orbslam") or params.get("estimates") or finished_runs(s.output):
        return True, ""
    return False, ("on-board only, and no trajectory to evaluate: run 'agrumi slam' first, or give --orbslam or --estimate")


def _segment(path, progress=no_progress, **kw):
    from .segment import run_segment

    return run_segment(path, progress=progress, **kw)


def _calibrate_rig(path, progress=no_progress, **kw):
    from .rig import run_calibrate_rig

    return run_calibrate_rig(path, progress=progress, **kw)


def _localize(path, progress=no_progress, **kw):
    from .localize import run_localize

    return run_localize(path, progress=progress, **kw)


def _track(path, progress=no_progress, **kw):
    from .track import run_track

    return run_track(path, progress=progress, **kw)


def _evaluate(path, progress=no_progress, **kw):
    from .evaluate import run_evaluate

    return run_evaluate(path, progress=progress, **kw)


def _segment_writes() -> tuple[str, ...]:
    from .segment import OUTPUTS

    return OUTPUTS


#: every file ``track`` writes (``track.write_track_outputs``). Listed here, not
#: imported from track: that import (clocksync, fusion, numba) cost every
#: command about a second of start-up
TRACK_OUTPUTS = ("trajectory.tum", "tcp_trajectory.tum", "camera_trajectory.csv", "trajectory_quality.csv", "time_offsets.json",
                 "verdicts.json", "rig_refined.json")


def _track_writes() -> tuple[str, ...]:
    return tuple(n for n in TRACK_OUTPUTS if n != "rig_refined.json")


STAGES: dict[str, Stage] = {
    s.name: s
    for s in (
        Stage("segment", (), (), (), _segment_writes(),
              ("onboard.video", "onboard.intrinsics", "onboard.gripper_calibration", "gripper", "storage_marker", "thresholds",
               "segmentation"), _onboard_media, _always, _segment),
        Stage("calibrate-rig", (), (), (), ("rig.json",), ("external_cameras", "gripper"), _external_media, _has_rig,
              _calibrate_rig, {"refine": True, "n_frames": 60}),
        Stage("localize", ("calibrate-rig",), ("rig.json",), (), ("marker_poses.csv",), ("external_cameras", "gripper"),
              _external_media, _has_rig, _localize),
        # track reads segment's on-board rotation (the IMU's clock) and storage
        # views: without them it would fall back on a 0 s IMU offset
        Stage("track", ("segment", "localize"), ("marker_poses.csv", "rig.json", "onboard_rotation.csv", "segments.json",
                                                 "tag_detection.pkl"), (),
              _track_writes(), ("onboard", "gripper", "storage_marker", "external_cameras"), _imu_media, _has_rig, _track,
              {"method": "smoother", "max_imu_gap_s": 0.1, "refine_rig": False}),
        # evaluate compares agrumi slam's trajectories too, when they are there
        # on board only, it compares agrumi slam's runs (or a given trajectory) alone
        Stage("evaluate", ("segment", "track"), ("segments.json",), SLAM_TRAJECTORIES,
              ("evaluation.json", "figures/"), ("groundtruth",), _groundtruth_media, _can_evaluate, _evaluate,
              {"gt": None, "gt_format": "tum", "gt_body": None, "T_body_cam": None, "gt_offset": 0.0, "orbslam": None,
               "orbslam_offset": 0.0, "estimates": {}, "alignment": "se3", "max_diff": 0.01},
              rig_reads=("marker_poses.csv", "trajectory.tum", "time_offsets.json")),
    )
}
ORDER = list(STAGES)
#: which stage writes each output
PRODUCER = {name: st.name for st in STAGES.values() for name in st.writes}


# -- hashing ------------------------------------------------------------------------------
def _outputs_of(output: Path, names) -> list[Path]:
    paths = []
    for n in names:
        p = output / n.rstrip("/")
        if n.endswith("/"):
            paths += sorted(q for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")) if p.is_dir() else []
        elif p.is_file():
            paths.append(p)
    return paths


def _config_fields(raw: dict, prefixes: tuple[str, ...]) -> str:
    """sha256 of the session.yaml values a stage reads (a missing one counts as None)."""
    picked = {}
    for pre in prefixes:
        node: Any = raw
        for k in pre.split("."):
            node = node.get(k) if isinstance(node, dict) else None
        picked[pre] = node
    return hashlib.sha256(json.dumps(picked, sort_keys=True, default=str).encode()).hexdigest()


def stage_inputs(stage: Stage, session: Session, cache: dict | None = None) -> dict:
    """What a stage's result depends on: its parameters are added by the caller."""
    raw = io.read_yaml(session.root / "session.yaml")
    files = {}
    for p in stage.media(session) + [session.output / n for n in stage.required(session) + stage.optional_reads]:
        if p.is_file():
            files[_rel(p, session)] = io.sha256_file(p, cache)
    return {"session_yaml_fields": _config_fields(raw if isinstance(raw, dict) else {}, stage.fields), "files": files}


def _rel(p: Path, session: Session) -> str:
    try:
        return str(p.relative_to(session.root))
    except ValueError:
        return str(p)


# -- records --------------------------------------------------------------------------------
def record_path(session: Session, stage: str) -> Path:
    return session.output / RECORDS / f"{stage}.json"


def read_record(session: Session, stage: str) -> dict | None:
    p = record_path(session, stage)
    if not p.is_file():
        return None
    try:
        r = io.read_json(p)
    except Exception:  # a record we cannot read is no record: the stage reruns
        return None
    return r if isinstance(r, dict) else None


def write_record(session: Session, stage: Stage, params: dict, inputs: dict, seconds: float, cache: dict) -> dict:
    outputs = {_rel(p, session): io.sha256_file(p, cache) for p in _outputs_of(session.output, stage.writes)}
    rec = {"stage": stage.name, "agrumi_version": __version__, "parameters": params, "inputs": inputs, "outputs": outputs,
           "seconds": round(seconds, 3), "hash_cache": cache}
    io.write_json(record_path(session, stage.name), rec)
    return rec


def up_to_date(session: Session, stage: Stage, params: dict) -> tuple[bool, str]:
    """(True, "") when the stage's record matches its inputs, parameters and
    outputs as they are now; else (False, what changed)."""
    rec = read_record(session, stage.name)
    if rec is None:
        return False, "never run"
    if rec.get("agrumi_version") != __version__:
        return False, f"run by agrumi {rec.get('agrumi_version')}"
    if rec.get("parameters") != stage.recorded(params):
        return False, "other parameters"
    cache = rec.get("hash_cache") if isinstance(rec.get("hash_cache"), dict) else {}
    now = stage_inputs(stage, session, cache)
    old = rec.get("inputs") or {}
    if now["session_yaml_fields"] != old.get("session_yaml_fields"):
        return False, "session.yaml changed where it reads"
    changed = sorted(set(now["files"].items()) ^ set((old.get("files") or {}).items()))
    if changed:
        return False, f"input {changed[0][0]} changed"
    outputs = {_rel(p, session): p for p in _outputs_of(session.output, stage.writes)}
    recorded = rec.get("outputs") or {}
    if set(outputs) != set(recorded) or any(io.sha256_file(p, cache) != recorded[k] for k, p in outputs.items()):
        return False, "its outputs changed or are missing"
    return True, ""


def _jsonable(params: dict) -> dict:
    return json.loads(json.dumps(params, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


# -- prerequisites ----------------------------------------------------------------------------
def check_prerequisites(name: str, session: Session, params: dict | None = None) -> None:
    """One line naming the stage to run first, when a stage's inputs are
    missing, or stale (written by a stage whose own inputs have changed since)."""
    stage = STAGES[name]
    ok, why = stage.applies(session, stage.params if params is None else params)
    if not ok:
        raise InputError(f"{session.root / 'session.yaml'}: '{name}' does not apply: {why}")
    for n in stage.required(session):
        if not (session.output / n).is_file():
            producer = PRODUCER.get(n, "?")
            raise InputError(f"{session.output / n}: not found; run 'agrumi {producer} {session.root}' first")
    for before in stage.after:
        rec = read_record(session, before)
        if rec is None:
            continue  # written by hand or by an older agrumi: existence is all we can check
        ok, why = up_to_date(session, STAGES[before], rec.get("parameters") or {})
        if not ok:
            raise InputError(f"{session.output}: the '{before}' outputs are stale ({why}); "
                             f"run 'agrumi {before} {session.root}' first (or 'agrumi run {session.root}')")


def handed_over(name: str, results: dict[str, Any]) -> dict:
    """What stage ``name`` can take from the ``results`` of stages run before it
    in the same process, so that no work is done twice: ``localize`` takes the
    body-marker detections ``calibrate-rig --refine`` made on the same videos
    with the same detector (decoding them again was a third of the demo's
    pipeline time). These are not parameters: the outputs are the same."""
    if name == "localize":
        detections = getattr(results.get("calibrate-rig"), "body_detections", None)
        if detections is not None:
            return {"detections": detections}
    return {}


def run_if_needed(name: str, session_path: str | Path, force: bool = True, progress: ProgressFn = no_progress,
                  params: dict | None = None, handover: dict | None = None) -> tuple[Any, str | None, float]:
    """One stage: (its result, None, seconds) when it ran, (None, why, 0) when
    it was skipped (it does not apply, or, unless ``force``, it is up to date).
    Prerequisites are checked first; its record is written after.
    ``handover``: from ``handed_over``, passed to the stage's function, not recorded."""
    stage = STAGES[name]
    session = load_session(session_path, needs="onboard" if name == "segment" else None)
    params = dict(stage.params if params is None else params)
    ok, why = stage.applies(session, params)
    if not ok:
        return None, why, 0.0
    if not force and up_to_date(session, stage, params)[0]:
        return None, "up to date", 0.0
    check_prerequisites(name, session, params)
    rec = read_record(session, name) or {}
    cache = rec.get("hash_cache") if isinstance(rec.get("hash_cache"), dict) else {}
    inputs = stage_inputs(stage, session, cache)
    t0 = time.perf_counter()
    result = stage.run(session_path, progress=progress, **params, **(handover or {}))
    dt = time.perf_counter() - t0
    write_record(session, stage, stage.recorded(params), inputs, dt, cache)
    return result, None, dt


def run_stage(name: str, session_path: str | Path, progress: ProgressFn = no_progress, **params) -> Any:
    """One stage, as its command runs it: prerequisites checked (a stage that
    does not apply is an error here), its function called, its record written."""
    session = load_session(session_path, needs="onboard" if name == "segment" else None)
    ok, why = STAGES[name].applies(session, params)
    if not ok:
        raise InputError(f"{session.root / 'session.yaml'}: '{name}' does not apply: {why}")
    return run_if_needed(name, session_path, True, progress, params)[0]
