"""``agrumi run`` over a field day of sessions: sequential, two at once, and on
Ray (issue 17, point 7).

N quick-preset sessions (seeds 1..N) are simulated once; each mode then runs
the whole pipeline (segment, calibrate-rig, localize, track, evaluate) on a
fresh copy of them (the session files copied, the videos symlinked: the
stages only read them), so every mode starts with no outputs:

- ``seq``: ``run_sessions(paths, jobs=1)``: one session after the other, each
  session's decoding split over both cores;
- ``jobs2``: ``run_sessions(paths, jobs=2)``: two sessions at once in a local
  process pool, each decoding on one core (``AGRUMI_WORKERS=1``);
- ``ray``: ``ray.init(num_cpus=2, include_dashboard=False,
  log_to_driver=False)``, then ``run_sessions(paths, use_ray=True)``: each
  session a Ray task asking for ``batch.SESSION_CPUS`` = 2 CPUs, so one at a
  time here, then ``ray.shutdown()``.

Each mode runs in a fresh Python process, as ``agrumi run`` would (the process
pool of ``jobs2`` forks it; a fork of the process that has just run the other
modes' FFmpeg and OpenCV threads is not what a user runs). The wall time is
that of ``run_sessions`` alone; Ray's start and shutdown are timed beside it.
An untimed warm-up (``agrumi run`` on one more copy of session 1, in its own
process) loads numba's compiled fusion kernels first, or compiles them if the
cache is stale, so that no mode pays that.

Reported per mode: wall time, sessions per hour, the sum of every session's
stage times, (wall - sequential wall) / N (for Ray: its overhead per task),
the peak resident memory of all the mode's processes (sampled from /proc
every 0.2 s: the driver, its workers, and for Ray its own daemons), and the
mean time of each stage per session. Then whether each session's track
outputs (trajectory.tum, tcp_trajectory.tum, camera_trajectory.csv,
trajectory_quality.csv, time_offsets.json, verdicts.json) are byte-identical
across the modes, and which other outputs differ.

On 2 cores there is little to gain: one session's decoding (most of segment
and localize) already fills both cores, so two sessions at once gain only
where a stage runs on one core (calibrate-rig's adjustment, track, evaluate)
while the other decodes; and Ray's tasks ask for 2 of the 2 CPUs, so they run
one at a time, as sequentially.

The outputs are compared pair by pair too: the segment outputs depend on how
many ranges the on-board video is decoded in (``AGRUMI_WORKERS``: 2 here
sequentially and on Ray, 1 per session with jobs=2), and track reads them.

    python benchmarks/batch.py [--sessions 6] [--modes seq,jobs2,ray] [--keep DIR [--report-only]] [--no-warmup]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

MODES = ("seq", "jobs2", "ray")
TRACK_FILES = ("trajectory.tum", "tcp_trajectory.tum", "camera_trajectory.csv", "trajectory_quality.csv", "time_offsets.json",
               "verdicts.json")
VIDEO_SUFFIXES = {".mp4", ".mov", ".m4v", ".avi", ".mkv"}
#: outputs that differ between runs by design (run times, hash caches, dates)
NOT_COMPARED = ("records/", "report.html", "run.log")


# -- the sessions ------------------------------------------------------------------------------
def simulate_sessions(sim: Path, n: int) -> list[dict]:
    """Sessions seed 1..n under ``sim`` (kept ones are reused); their durations and frames."""
    from agrumi.sim.session import simulate

    sim.mkdir(parents=True, exist_ok=True)
    info_path = sim / "info.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else {}
    out = []
    for k in range(1, n + 1):
        name = f"session-{k:02d}"
        if name not in info or not (sim / name / "session.yaml").is_file():
            t0 = time.perf_counter()
            r = simulate(sim / name, "quick", seed=k, overwrite=True)
            info[name] = {"seed": k, "duration_s": r.duration_s, "onboard_frames": r.onboard_frames,
                          "external_frames": r.external_frames, "simulate_s": round(time.perf_counter() - t0, 1)}
            info_path.write_text(json.dumps(info, indent=1))
            print(f"simulated {name} (seed {k}): {r.duration_s:.1f} s, {r.onboard_frames} on-board frames, "
                  f"{info[name]['simulate_s']:.0f} s to render", flush=True)
        out.append(info[name])
    return out


def fresh_copy(sim: Path, dest: Path, names: list[str]) -> list[Path]:
    """The simulated sessions copied to ``dest`` with empty outputs, videos symlinked."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)

    def copy(src, dst):
        if Path(src).suffix.lower() in VIDEO_SUFFIXES:
            os.symlink(os.path.abspath(src), dst)
        else:
            shutil.copy2(src, dst)

    def ignore(d, entries):
        return entries if Path(d).name == "output" else []  # the folder, none of its contents

    paths = []
    for name in names:
        shutil.copytree(sim / name, dest / name, copy_function=copy, ignore=ignore)
        paths.append(dest / name)
    return paths


# -- memory: every process below one pid, from /proc ------------------------------------------------
def _tree_rss_bytes(root_pid: int) -> int:
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    page = os.sysconf("SC_PAGE_SIZE")
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
            with open(f"/proc/{d}/statm") as f:
                rss[int(d)] = int(f.read().split()[1]) * page
        except (OSError, ValueError, IndexError):
            continue
        ppid = int(stat[stat.rindex(")") + 2:].split()[1])  # after "(comm)": state, ppid
        children.setdefault(ppid, []).append(int(d))
    total, todo = 0, [root_pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo += children.get(p, [])
    return total


class PeakMemory:
    """The largest total resident memory of a process tree while it runs."""

    def __init__(self, pid: int, period_s: float = 0.2):
        self.pid, self.period, self.peak = pid, period_s, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _tree_rss_bytes(self.pid))
            self._stop.wait(self.period)

    def stop(self) -> int:
        self._stop.set()
        self._thread.join()
        return self.peak


# -- one mode, in its own process ------------------------------------------------------------------
def run_mode(mode: str, paths: list[str], result: Path) -> None:
    from dataclasses import asdict

    from agrumi.batch import SESSION_CPUS, run_sessions

    extra = {}
    if mode == "ray":
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        extra["ray_init_s"] = time.perf_counter() - t0
        extra["session_cpus"] = SESSION_CPUS
    t0 = time.perf_counter()
    runs = run_sessions(paths, jobs=2 if mode == "jobs2" else 1, use_ray=mode == "ray")
    wall = time.perf_counter() - t0
    if mode == "ray":
        t1 = time.perf_counter()
        ray.shutdown()
        extra["ray_shutdown_s"] = time.perf_counter() - t1
    result.write_text(json.dumps({"mode": mode, "wall_s": wall, "runs": [asdict(r) for r in runs], **extra}, indent=1))


def spawn_mode(mode: str, paths: list[Path], result: Path) -> tuple[dict, int]:
    """``run_mode`` in a fresh interpreter; (its result, peak memory of its process tree in bytes)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--run-mode", mode, "--result", str(result), *map(str, paths)]
    proc = subprocess.Popen(cmd)
    mem = PeakMemory(proc.pid)
    rc = proc.wait()
    peak = mem.stop()
    if rc != 0:
        raise SystemExit(f"mode {mode}: exit code {rc}")
    res = json.loads(result.read_text())
    res["peak_memory_bytes"] = peak
    result.write_text(json.dumps(res, indent=1))
    return res, peak


# -- comparing the outputs --------------------------------------------------------------------------
def sha(p: Path) -> str | None:
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None


def sha_relocated(p: Path, session: Path) -> str | None:
    """sha256 with the session's own folder written as SESSION (evaluation.json
    names its reference file by its absolute path, which differs between copies)."""
    if not p.is_file():
        return None
    b = p.read_bytes().replace(str(session).encode(), b"SESSION")
    return hashlib.sha256(b).hexdigest()


def output_files(session: Path) -> set[str]:
    out = session / "output"
    return {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()
            and not any(str(p.relative_to(out)).startswith(n) for n in NOT_COMPARED)}


def compare(roots: dict[str, Path], names: list[str]) -> tuple[list[tuple[str, bool, list[str]]], dict[str, list[str]]]:
    """Per session: (name, track outputs identical across modes, those that differ);
    and {other output: sessions where it differs}."""
    rows, others = [], {}
    for name in names:
        dirs = {m: r / name for m, r in roots.items()}
        differ = [f for f in TRACK_FILES if len({sha(d / "output" / f) for d in dirs.values()}) != 1
                  or any(not (d / "output" / f).is_file() for d in dirs.values())]
        rows.append((name, not differ, differ))
        every = set().union(*(output_files(d) for d in dirs.values())) - set(TRACK_FILES)
        for f in sorted(every):
            if len({sha_relocated(d / "output" / f, d) for d in dirs.values()}) != 1:
                others.setdefault(f, []).append(name)
    return rows, others


def track_differences(a: Path, b: Path, names: list[str]) -> str:
    """How far apart two modes' trajectories, clocks, verdicts and errors are."""
    import numpy as np

    from agrumi.io import read_tum

    lines = ["| session | max position difference (mm) | IMU clock offset difference (ms) | same verdicts | same task frames "
             "| position RMSE against the truth (mm) |", "|---|---|---|---|---|---|"]
    for name in names:
        try:
            lines.append(_difference_row(a / name / "output", b / name / "output", name, read_tum, np))
        except (OSError, KeyError, ValueError, TypeError) as e:
            lines.append(f"| {name} | not comparable: {e} | | | | |")
    return "\n".join(lines)


def _difference_row(oa: Path, ob: Path, name: str, read_tum, np) -> str:
    """One session's row of ``track_differences``."""
    _, pa, _ = read_tum(oa / "trajectory.tum")
    _, pb, _ = read_tum(ob / "trajectory.tum")
    dp = f"{np.linalg.norm(pa - pb, axis=1).max() * 1e3:.3f}" if pa.shape == pb.shape else "lengths differ"
    ja, jb = (json.loads((o / "time_offsets.json").read_text()) for o in (oa, ob))
    d_imu = (jb["imu"]["time_offset_s"] - ja["imu"]["time_offset_s"]) * 1e3
    va, vb = ([t["verdict"] for t in json.loads((o / "verdicts.json").read_text())["tasks"]] for o in (oa, ob))
    sa, sb = ([(t["start_frame"], t["end_frame"]) for t in json.loads((o / "segments.json").read_text())["tasks"]] for o in (oa, ob))
    try:
        ea, eb = (json.loads((o / "evaluation.json").read_text())["methods"]["smoother"]["session"]["translation_m"]["rmse"] * 1e3
                  for o in (oa, ob))
        err = f"{ea:.2f} / {eb:.2f}"
    except (OSError, KeyError, ValueError):
        err = "-"
    return (f"| {name} | {dp} | {d_imu:+.3f} | {'yes' if va == vb else f'{va} / {vb}'} | "
            f"{'yes' if sa == sb else f'{sa} / {sb}'} | {err} |")


# -- the report -------------------------------------------------------------------------------------------
def report(results: dict[str, dict], peaks: dict[str, int], sims: list[dict], names: list[str], roots: dict[str, Path]) -> None:
    from agrumi.stages import ORDER

    n = len(names)
    dur = sum(s["duration_s"] for s in sims) / n
    frames = sum(s["onboard_frames"] for s in sims) / n
    print(f"\n# agrumi run over {n} quick-preset sessions (seeds 1-{n}; {dur:.1f} s of recording and {frames:.0f} on-board "
          f"frames each on average), {len(os.sched_getaffinity(0))} cores\n")
    seq = results.get("seq")
    print("| mode | wall (s) | sessions per hour | sum of stage times (s) | sum / wall | (wall - sequential wall) / N (s) "
          "| peak memory, all processes (MB) | failed sessions |")
    print("|---|---|---|---|---|---|---|---|")
    for mode, r in results.items():
        wall = r["wall_s"]
        total = sum(sum(x["stage_times"].values()) for x in r["runs"])
        over = f"{(wall - seq['wall_s']) / n:+.1f}" if seq is not None and mode != "seq" else "-"
        failed = sum(x["failure"] is not None for x in r["runs"])
        label = {"seq": "sequential (jobs=1)", "jobs2": "jobs=2 (process pool)", "ray": "Ray, local, num_cpus=2"}[mode]
        print(f"| {label} | {wall:.1f} | {n / wall * 3600:.0f} | {total:.1f} | {total / wall:.2f} | {over} | "
              f"{peaks[mode] / 2**20:.0f} | {failed} |")
    if "ray" in results:
        r = results["ray"]
        print(f"\nRay: start {r['ray_init_s']:.1f} s and shutdown {r['ray_shutdown_s']:.1f} s (not in its wall time); "
              f"each session a task of {r['session_cpus']} CPUs.")
        if seq is not None:
            print(f"Ray's overhead per task: ({r['wall_s']:.1f} - {seq['wall_s']:.1f}) / {n} = "
                  f"{(r['wall_s'] - seq['wall_s']) / n:+.2f} s.")
            # the stages' own times vary from run to run by more than that: the
            # time outside the stages (loading, hashing, reports, and Ray's
            # scheduling and transfers) is the steadier measure
            out = {m: (results[m]["wall_s"] - sum(sum(x["stage_times"].values()) for x in results[m]["runs"])) / n
                   for m in ("seq", "ray")}
            print(f"Time outside the stages per session: sequential {out['seq']:.2f} s, Ray {out['ray']:.2f} s "
                  f"(difference {out['ray'] - out['seq']:+.2f} s per task).")
    if seq is not None:
        gains = ", ".join(f"{m} {seq['wall_s'] / r['wall_s']:.2f}x" for m, r in results.items() if m != "seq")
        print(f"Speed-up over sequential: {gains}. On 2 cores one session's decoding (most of segment and localize) "
              "already uses both cores: two sessions at once gain only where a stage runs on one core (calibrate-rig's "
              "adjustment, track, evaluate) while the other decodes, and Ray's tasks of 2 CPUs run one at a time here.")

    print("\nMean seconds per session of each stage:\n")
    print("| mode | " + " | ".join(ORDER) + " | all stages |")
    print("|---|" + "---|" * (len(ORDER) + 1))
    for mode, r in results.items():
        means = [sum(x["stage_times"].get(s, 0.0) for x in r["runs"]) / n for s in ORDER]
        print(f"| {mode} | " + " | ".join(f"{m:.1f}" for m in means) + f" | {sum(means):.1f} |")

    for mode, r in results.items():
        for x in r["runs"]:
            if x["failure"]:
                print(f"\n{mode}: {Path(x['session']).name} failed in {x['failed_stage']}: {x['failure']}")
    if len(roots) < 2:
        return
    modes = list(roots)
    ref = modes[0]
    print("\nOutputs compared byte for byte, records/, report.html and run.log aside (run times, dates), the session's own "
          "path written as SESSION (evaluation.json names its reference file by it).")
    for i, a in enumerate(modes):
        for b in modes[i + 1:]:
            prow, pother = compare({a: roots[a], b: roots[b]}, names)
            ident = sum(ok for _, ok, _ in prow)
            print(f"\n{a} against {b}: track outputs byte-identical in {ident} of {n} sessions"
                  + (f"; other outputs that differ: {', '.join(pother)}" if pother else "; every other output too"))
            if a == ref and ident < n:
                print(f"\n{ref} / {b}:\n")
                print(track_differences(roots[a], roots[b], names))
    rows, _ = compare(roots, names)
    same = sum(ok for _, ok, _ in rows)
    print(f"\nTrack outputs ({', '.join(TRACK_FILES)}) byte-identical in all of {', '.join(roots)}: {same} of {n} sessions.")

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--modes", default=",".join(MODES), help="a comma-separated subset of seq, jobs2, ray")
    ap.add_argument("--keep", type=Path, default=None, help="keep everything in this folder (simulated sessions there are reused)")
    ap.add_argument("--no-warmup", action="store_true", help="skip the untimed warm-up run")
    ap.add_argument("--report-only", action="store_true", help="with --keep: print the report of the run kept there again")
    ap.add_argument("--run-mode", choices=MODES, help=argparse.SUPPRESS)  # internal: one mode, in its own process
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("paths", nargs="*", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.run_mode:
        run_mode(a.run_mode, a.paths, a.result)
        return
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or not modes or a.sessions < 1:
        ap.error(f"--modes: expected a subset of {','.join(MODES)}, got '{a.modes}'" if bad or not modes else "--sessions: 1 or more")
    if a.report_only:
        if not a.keep:
            ap.error("--report-only needs --keep DIR")
        root = a.keep.resolve()
        info = json.loads((root / "sim/info.json").read_text())
        names = [f"session-{k:02d}" for k in range(1, a.sessions + 1)]
        results = {m: json.loads((root / f"{m}.json").read_text()) for m in modes}
        report(results, {m: r.get("peak_memory_bytes", 0) for m, r in results.items()}, [info[n] for n in names], names,
               {m: root / m for m in modes})
        return
    tmp = None
    if a.keep:
        root = a.keep.resolve()
        root.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="agrumi-batch-")
        root = Path(tmp.name)
    try:
        t_start = time.perf_counter()
        print(f"# benchmarks/batch.py: {a.sessions} sessions, modes {', '.join(modes)}, in {root}\n", flush=True)
        sims = simulate_sessions(root / "sim", a.sessions)
        names = [f"session-{k:02d}" for k in range(1, a.sessions + 1)]
        if not a.no_warmup:
            warm = fresh_copy(root / "sim", root / "warmup", names[:1])
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "agrumi", "run", str(warm[0]), "--quiet"], check=False)
            print(f"warm-up (agrumi run on a copy of {names[0]}, untimed): {time.perf_counter() - t0:.1f} s", flush=True)
        results, peaks, roots = {}, {}, {}
        for mode in modes:
            paths = fresh_copy(root / "sim", root / mode, names)
            roots[mode] = root / mode
            results[mode], peaks[mode] = spawn_mode(mode, paths, root / f"{mode}.json")
            print(f"{mode}: {results[mode]['wall_s']:.1f} s", flush=True)
        report(results, peaks, sims, names, roots)
        print(f"\nwhole benchmark: {time.perf_counter() - t_start:.0f} s")
    finally:
        if tmp is not None:
            tmp.cleanup()


if __name__ == "__main__":
    main()
