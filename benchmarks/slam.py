"""The paper's Fig. 2 comparison, per task: agrumi's methods against ORB-SLAM3
(both modes) and the ground truth, on simulated sessions (issue 19).

For each preset and seed it simulates a session and runs agrumi's pipeline
(``pipeline.run_demo``: segment, calibrate-rig, localize, track, evaluate),
trains an ORB vocabulary on another session (seed ``--vocabulary-seed``, the
quick preset: a vocabulary of the tracked video would be optimistic), then
runs ``agrumi slam`` in each mode and ``agrumi evaluate``, and prints per task:

- agrumi's methods (smoother, eskf, rl, markers): ATE and rotation RMSE in the
  world frame, no alignment;
- ORB-SLAM3: the fraction of the task's frames tracked, its ATE with the task
  aligned on its own (SE(3) and Sim(3)), its rotation RMSE (Sim(3)), and
  per session the median time per frame and the map resets.

    python benchmarks/slam.py [--presets quick paper] [--seeds 0] [--modes mono mono-inertial | mono:forwards mono:backwards]
                              [--vocabulary-seed 99] [--pace F] [--keep DIR] [--json out.json]
                              [--wind M_S] [--repeating-foliage] [--no-map-first]
                              [--onboard-size WxH] [--sessions SESSION ...]

``--sessions`` takes sessions that are already simulated and through
``agrumi track`` (e.g. those ``benchmarks/sweep.py --keep`` leaves) instead of
simulating new ones.

Needs the optional extra ``agrumi[slam]``. ORB-SLAM3 is multi-threaded and not
deterministic: run it several times (``--seeds``) before reading a figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agrumi.evaluate import run_evaluate
from agrumi.pipeline import run_demo
from agrumi.sim.session import simulate
from agrumi.slam import run_slam, train_session_vocabulary

AGRUMI_METHODS = ("smoother", "eskf", "rl", "markers")


def _mm(s: dict | None) -> str:
    if not s or not s.get("n", 1) or "translation_m" not in s:
        return "-"
    return f"{s['translation_m']['rmse'] * 1e3:.1f}"


def _deg(s: dict | None) -> str:
    if not s or not s.get("n", 1) or "rotation_deg" not in s:
        return "-"
    return f"{s['rotation_deg']['rmse']:.2f}"


def one_session(root: Path, preset: str, seed: int, modes: list[str], vocabulary: Path, pace: float,
                sim_kwargs: dict, map_first: bool = True, existing: Path | None = None) -> dict:
    """``modes`` may name a mapping lap too, as ``mono:forwards`` (run_slam's
    ``map_backwards``); a plain mode runs agrumi slam's default."""
    size = "{}x{}".format(*sim_kwargs["onboard_size"]) if "onboard_size" in sim_kwargs else None
    path = existing or root / (f"{preset}-seed{seed}" + (f"-{size}" if size else ""))
    t0 = time.perf_counter()
    if existing is not None:
        run_evaluate(path)  # agrumi's methods, on the session as it is
    else:
        run_demo(path, preset=preset, seed=seed, scene=sim_kwargs)
    pipeline_s = time.perf_counter() - t0
    out = {"preset": preset, "seed": seed, "onboard_size": size,
           "pipeline_s": pipeline_s, "methods": {}, "slam": {}, "existing": existing is not None,
           "slow": slow_fraction(path)}
    ev = json.loads((path / "output" / "evaluation.json").read_text())
    out["tasks"] = ev["tasks"]
    for m in AGRUMI_METHODS:
        if m in ev["methods"]:
            out["methods"][m] = ev["methods"][m]["tasks"]
    for key in modes:
        mode, _, lap = key.partition(":")
        t0 = time.perf_counter()
        try:
            r = run_slam(path, mode=mode, vocabulary=vocabulary, map_first=map_first,
                         map_backwards={"": None, "forwards": False, "backwards": True}[lap],
                         **({} if pace is None else {"pace": pace}))
            err = None
        except Exception as e:  # a crash is a result here: it is what ORB-SLAM3 did
            r, err = None, str(e)
        slam_s = time.perf_counter() - t0
        meta = json.loads((path / "output" / f"slam-{mode}" / "slam.json").read_text())
        final = meta["passes"][meta["trajectory_from"]]
        row = {"error": err, "seconds": slam_s, "tracked_fraction": final["tracked_fraction"], "maps": final["maps"],
               "ms_per_frame": final["ms_per_frame_median"], "passes": meta["passes"], "warnings": meta["warnings"],
               "imu_inits": sum(p.get("imu_initializations") or 0 for p in meta["passes"].values()),
               "imu_fraction": final.get("imu_initialized_fraction"), "log": meta.get("orbslam3_log", {})}
        try:
            e = run_evaluate(path)
            name = f"orbslam3-{mode}"
            row["tasks"] = e.methods[name]["tasks"] if name in e.methods else None
        except Exception as ex:
            row["tasks"], row["evaluate_error"] = None, str(ex)
        row["map_lap"] = meta.get("map_lap")
        out["slam"][key] = row
    return out


def slow_fraction(session: Path, window_s: float = 0.5, step_m: float = 0.02) -> float:
    """The share of the session's time at which the camera (ground truth) had
    moved less than ``step_m`` over the last ``window_s``: a stand-in for
    ORB-SLAM3's rule that resets a map whose IMU was initialised less than
    10 s of moving time ago when two keyframe steps add up to under 2 cm
    (LocalMapping::Run; a keyframe every 0.25 s assumed)."""
    from agrumi.io import read_tum

    t, xyz, _ = read_tum(session / "groundtruth" / "trajectory.tum")
    k = int(np.searchsorted(t, t[0] + window_s))
    if k >= len(t):
        return float("nan")
    return float(np.mean(np.linalg.norm(xyz[k:] - xyz[:-k], axis=1) < step_m))


def _label(r: dict) -> str:
    size = f" at {r['onboard_size']}" if r.get("onboard_size") else ""
    return r["preset"] if r.get("existing") else f"{r['preset']} seed {r['seed']}{size}"


def table(results: list[dict], modes: list[str]) -> str:
    head = ["session", "task"] + [f"{m} ATE / rot" for m in AGRUMI_METHODS]
    for mode in modes:
        head += [f"ORB-SLAM3 {mode}: tracked", "ATE SE(3)", "ATE Sim(3) / rot"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        for k, task in enumerate(r["tasks"]):
            cells = [_label(r), str(task["index"])]
            for m in AGRUMI_METHODS:
                s = r["methods"].get(m, [None] * (k + 1))[k]
                cells.append(f"{_mm(s)} / {_deg(s)}")
            for mode in modes:
                row = r["slam"].get(mode, {})
                ts = (row.get("tasks") or [None] * (k + 1))[k]
                if ts is None:
                    cells += ["-", "-", "-"]
                    continue
                cells += [f"{ts['tracked_fraction']:.0%}", _mm(ts.get("task_aligned_se3")),
                          f"{_mm(ts.get('task_aligned_sim3'))} / {_deg(ts.get('task_aligned_sim3'))}"]
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    # why maps ended, from ORB-SLAM3's log over both laps (slam.LOG_EVENTS); IMU
    # initialisations counted per frame over both laps, the IMU fraction of the kept lap
    lines.append("| session | mode | frames tracked | maps | IMU initialisations | kept lap's frames on an IMU-initialised map | "
                 "resets: lost before the second inertial BA | resets: too little motion after IMU init | resets: bad IMU | "
                 "inertial BA 1 / 2 reached | "
                 "ms per frame (median) | slam wall (s) | crashed |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        for mode in modes:
            row = r["slam"].get(mode)
            if row:
                lg, inertial = row["log"], row["imu_fraction"] is not None
                imu = (f"{row['imu_inits']} | {row['imu_fraction']:.0%} | {lg.get('lost_before_inertial_ba2', '-')} | "
                       f"{lg.get('not_enough_motion_after_imu_init', '-')} | {lg.get('bad_imu_reset', '-')} | "
                       f"{lg.get('inertial_ba1', '-')} / {lg.get('inertial_ba2', '-')}") if inertial else "- | - | - | - | - | -"
                lines.append(f"| {_label(r)} | {mode} | {row['tracked_fraction']:.0%} | {row['maps']} | {imu} | "
                             f"{row['ms_per_frame']:.0f} | {row['seconds']:.0f} | {'yes' if row['error'] else 'no'} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["quick", "paper"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--modes", nargs="+", default=["mono", "mono-inertial"],
                    help="mono, mono-inertial, or mono:forwards / mono:backwards for the mapping lap's order "
                         "(default: agrumi slam's)")
    ap.add_argument("--vocabulary-seed", type=int, default=99)
    ap.add_argument("--pace", type=float, default=None, help="agrumi slam's default (slam.DEFAULT_PACE) unless given")
    ap.add_argument("--keep", type=Path, default=None, help="keep the sessions in this folder")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--wind", type=float, default=None)
    ap.add_argument("--repeating-foliage", action="store_true")
    ap.add_argument("--no-map-first", action="store_true", help="one ORB-SLAM3 pass instead of UMI's map, then localise")
    ap.add_argument("--sessions", nargs="+", type=Path, default=None)
    ap.add_argument("--onboard-size", default=None, help="WIDTHxHEIGHT of the on-board video (default: the preset's); "
                    "the vocabulary's session keeps the quick preset's")
    a = ap.parse_args()
    sim_kwargs = {}
    if a.onboard_size:
        from agrumi.sim.presets import parse_size

        sim_kwargs["onboard_size"] = parse_size(a.onboard_size)
    if a.wind:
        sim_kwargs["wind"] = a.wind
    if a.repeating_foliage:
        sim_kwargs["repeating_foliage"] = True
    print(f"# slam benchmark: {platform.machine()}, {len(os.sched_getaffinity(0))} cores, Python {sys.version.split()[0]}, "
          f"scene options {sim_kwargs or 'none'}\n", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = a.keep or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        voc_session = root / f"vocabulary-quick-seed{a.vocabulary_seed}"
        if not (voc_session / "session.yaml").is_file():
            simulate(voc_session, "quick", seed=a.vocabulary_seed, overwrite=True,
                     **{k: v for k, v in sim_kwargs.items() if k != "onboard_size"})
        t0 = time.perf_counter()
        voc = root / "vocabulary.txt"
        train_session_vocabulary([voc_session], voc)
        print(f"vocabulary: {time.perf_counter() - t0:.1f} s (quick seed {a.vocabulary_seed})", flush=True)
        results = []
        runs = [(p, sd, None) for p in a.presets for sd in a.seeds] if not a.sessions else \
            [(s.name, 0, s) for s in a.sessions]
        for preset, seed, existing in runs:
            r = one_session(root, preset, seed, a.modes, voc, a.pace, sim_kwargs, not a.no_map_first, existing)
            results.append(r)
            print(f"{preset} seed {seed}: done ({r['pipeline_s']:.0f} s pipeline, "
                  + ", ".join(f"{m} {v['seconds']:.0f} s" for m, v in r["slam"].items()) + ")", flush=True)
        print()
        print(table(results, a.modes))
        # a "-" in the table is explained here, never left silent
        print()
        for r in results:
            print(f"{_label(r)}: the camera moved under 2 cm in the last 0.5 s for {r['slow']:.0%} of the session (ground truth)")
        for r in results:
            for mode, v in r["slam"].items():
                for what in ("error", "evaluate_error"):
                    if v.get(what):
                        print(f"{_label(r)} {mode}: {what.replace('_', ' ')}: {v[what]}")
                for w in v.get("warnings") or []:
                    print(f"{_label(r)} {mode}: warning: {w}")
        if a.json:
            a.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
