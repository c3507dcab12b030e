"""``agrumi run``: the pipeline (``stages.STAGES``) over one session or a field
day of sessions, resumable, on this machine or a Ray cluster.

A stage whose record matches what is on disk is skipped; a session that fails
is reported (one line, and its traceback in ``output/run.log``) and the others
go on. Sessions run in parallel without oversubscribing the cores: with
``jobs`` sessions at once, each session's decoding gets ``cores // jobs``
worker processes (``AGRUMI_WORKERS``).
"""

from __future__ import annotations

import multiprocessing
import os
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path

from . import io
from .config import load_session
from .errors import AgrumiError, InputError
from .progress import ProgressFn, no_progress
from .stages import ORDER, STAGES, handed_over, read_record, run_if_needed

#: the decoding workers a session may start (detection.py reads it)
WORKERS_ENV = "AGRUMI_WORKERS"


@dataclass
class SessionRun:
    """What ``agrumi run`` did to one session: the summary table's row."""

    session: str
    name: str = ""
    ran: list[str] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # stage: why
    stage_times: dict[str, float] = field(default_factory=dict)  # stages run now, seconds
    tasks: int | None = None
    complete: int | None = None
    verdicts: dict[str, int] = field(default_factory=dict)  # verdict: how many tasks
    task_verdicts: list[str] = field(default_factory=list)  # each task's, in order
    warnings: list[str] = field(default_factory=list)
    failure: str | None = None
    failed_stage: str | None = None
    report: str | None = None


def find_sessions(paths: list[str | Path]) -> list[Path]:
    """Each path is a session (a folder with session.yaml, or the file), or a
    folder searched for session.yaml files (a field day's folder)."""
    found: list[Path] = []
    for p in map(Path, paths):
        if p.is_file() and p.name == "session.yaml":
            found.append(p.parent)
        elif (p / "session.yaml").is_file():
            found.append(p)
        elif p.is_dir():
            subs = sorted(q.parent for q in p.rglob("session.yaml") if not any(part.startswith(".") for part in q.parts))
            if not subs:
                raise InputError(f"{p}: no session.yaml in it or below it")
            found += subs
        else:
            raise InputError(f"{p}: not found (expected a session folder or a folder of sessions)")
    # a session given twice runs once
    return list(dict.fromkeys(q.resolve() for q in found))


def _stage_names(until: str | None, only: str | None) -> list[str]:
    for opt, v in (("--until", until), ("--only", only)):
        if v is not None and v not in STAGES:
            raise InputError(f"{opt}: '{v}' is not one of {', '.join(ORDER)}")
    if only:
        return [only]
    return ORDER[: ORDER.index(until) + 1] if until else list(ORDER)


def run_session(path: str | Path, until: str | None = None, only: str | None = None, force: bool = False,
                progress: ProgressFn = no_progress, report: bool = True) -> SessionRun:
    """Every stage the session can run, in order, each skipped when up to date.
    Never raises for the session's own failures: they are in the result."""
    names = _stage_names(until, only)
    res = SessionRun(str(path), name=Path(path).name)  # the folder: unique in a field day
    session = stage = None
    try:
        session = load_session(path, needs="onboard")
        if "track" in names:
            from .compiled import start_background_warm_up

            start_background_warm_up()  # numba's first compile on a core the stages before track leave idle
        results: dict = {}
        for name in names:
            stage = STAGES[name]
            out, skipped, dt = run_if_needed(name, path, force, progress, handover=handed_over(name, results))
            if skipped is not None:
                res.skipped[name] = skipped
                continue
            results[name] = out
            res.ran.append(name)
            res.stage_times[name] = round(dt, 2)
            res.warnings += [str(w) for w in getattr(out, "warnings", []) or []]
            if name == "track":
                res.warnings += [str(w) for w in (getattr(out, "offsets", None) or {}).get("warnings", [])]
        stage = None
    except Exception as e:  # noqa: BLE001 - isolation: one session's failure must not stop the others
        res.failed_stage = stage.name if stage is not None else None
        res.failure = " ".join(str(e).split()) if isinstance(e, AgrumiError) else f"{type(e).__name__}: {e} (a bug: see run.log)"
        _write_log(path, res, traceback.format_exc())
    if session is not None:
        _summarise(session, res)
        if report:
            res.report = _write_report(path, res)
    return res


def _write_log(path, res: SessionRun, tb: str) -> None:
    try:
        s = load_session(path, needs="onboard")
        log = s.output / "run.log"
        io.make_dirs(s.output)
    except AgrumiError:
        return  # no session.yaml to find output/ by: the one line is all there is
    stage = f" in '{res.failed_stage}'" if res.failed_stage else ""
    io.write_text(log, f"agrumi run{stage}: {res.failure}\n\n{tb}")


def _summarise(session, res: SessionRun) -> None:
    seg = session.output / "segments.json"
    try:
        if seg.is_file():
            tasks = io.read_segments(seg)["tasks"]
            res.tasks, res.complete = len(tasks), sum(bool(t.get("complete")) for t in tasks)
        ver = session.output / "verdicts.json"
        if ver.is_file():
            for v in io.read_json(ver).get("tasks", []):
                res.verdicts[v["verdict"]] = res.verdicts.get(v["verdict"], 0) + 1
                res.task_verdicts.append(v["verdict"])
    except (AgrumiError, KeyError, TypeError, AttributeError):
        pass  # a summary of what is readable; the stages' own errors are the failure
    # the stage times of this run, and the recorded ones of stages skipped as up to date
    for name in ORDER:
        if name not in res.stage_times:
            rec = read_record(session, name)
            if rec and isinstance(rec.get("seconds"), (int, float)) and res.skipped.get(name) == "up to date":
                res.stage_times.setdefault(name, float(rec["seconds"]))


def _write_report(path, res: SessionRun) -> str | None:
    try:
        from .report import write_session_report

        return str(write_session_report(path, stage_times=res.stage_times, warnings=res.warnings, failure=res.failure))
    except AgrumiError:
        return None


def _worker(args) -> dict:
    path, until, only, force, workers = args
    os.environ[WORKERS_ENV] = str(workers)
    return asdict(run_session(path, until, only, force))


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_sessions(paths: list[str | Path], until: str | None = None, only: str | None = None, force: bool = False,
                 jobs: int = 1, ray_address: str | None = None, use_ray: bool = False,
                 progress: ProgressFn = no_progress) -> list[SessionRun]:
    """``agrumi run``: every session, ``jobs`` at a time (or as Ray tasks); the
    results in the order the sessions were given."""
    sessions = find_sessions(paths)
    _stage_names(until, only)
    if jobs < 1:
        raise InputError(f"--jobs: expected 1 or more, got {jobs}")
    if use_ray:
        return _run_on_ray(sessions, until, only, force, ray_address, progress)
    progress("run", 0, len(sessions))
    if jobs == 1 or len(sessions) == 1:
        out = []
        for k, s in enumerate(sessions):
            out.append(run_session(s, until, only, force, progress=progress))
            progress("run", k + 1, len(sessions))
        return out
    jobs = min(jobs, len(sessions))
    workers = max(1, cpu_count() // jobs)  # decoding fills the cores it is given: share them
    results: dict[Path, SessionRun] = {}
    # spawned, not forked: the parent may hold threads (progress bars, numba) whose locks a fork would copy
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futs = {pool.submit(_worker, (s, until, only, force, workers)): s for s in sessions}
        for k, f in enumerate(as_completed(futs)):
            results[futs[f]] = SessionRun(**f.result())
            progress("run", k + 1, len(sessions))
    return [results[s] for s in sessions]


def _run_on_ray(sessions, until, only, force, address, progress) -> list[SessionRun]:
    try:
        import ray
    except ImportError:
        raise InputError("--ray: Ray is not installed (pip install 'agrumi[ray]')") from None
    address = address or os.environ.get("RAY_ADDRESS")
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=cpu_count(), include_dashboard=False, log_to_driver=False)
    cpus = max(1, min(SESSION_CPUS, int(ray.cluster_resources().get("CPU", 1))))
    task = ray.remote(num_cpus=cpus)(_worker)
    refs = [task.remote((str(s), until, only, force, cpus)) for s in sessions]
    progress("run", 0, len(sessions))
    out = []
    for k, r in enumerate(refs):
        out.append(SessionRun(**ray.get(r)))
        progress("run", k + 1, len(sessions))
    return out


#: the CPUs one session's Ray task asks for: its decoding splits each video into
#: this many ranges (docs/scale-out.md)
SESSION_CPUS = 2


def write_run_report(path: str | Path, runs: list[SessionRun]) -> Path:
    from .report import write_run_report as _write

    return _write(path, [asdict(r) for r in runs])


@dataclass
class RunResult:
    sessions: list[SessionRun]
    report: Path | None = None
    export: object | None = None  # export.ExportResult
    export_failure: str | None = None


def run_and_report(paths: list[str | Path], until: str | None = None, only: str | None = None, force: bool = False,
                   jobs: int = 1, ray_address: str | None = None, use_ray: bool = False, export: str | Path | None = None,
                   export_format: str = "umi", report: str | Path | None = None, progress: ProgressFn = no_progress) -> RunResult:
    """``agrumi run``: the sessions, then (``export``) one dataset of every
    session that completed, then the run's HTML report."""
    runs = run_sessions(paths, until, only, force, jobs, ray_address, use_ray, progress)
    res = RunResult(runs)
    if export is not None:
        from .export import ExportOptions, run_export

        good = [r.session for r in runs if r.failure is None]
        try:
            if not good:
                raise InputError(f"{export}: no session ran without a failure; nothing to export")
            res.export = run_export(good, export, export_format, ExportOptions(), progress=progress)
        except AgrumiError as e:  # the sessions' results stand; the export's failure is reported beside them
            res.export_failure = str(e)
    first = Path(paths[0])
    target = Path(report) if report else (first.parent if (first / "session.yaml").is_file() else first) / "agrumi-run-report.html"
    res.report = write_run_report(target, runs)
    return res
