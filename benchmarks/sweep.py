"""The whole chain over many simulated sessions, as a user runs it: the spread of
the errors, not one seed's figures (issue 15).

Each session is simulated (``agrumi simulate``), then ``agrumi segment``,
``calibrate-rig``, ``localize`` and ``track`` run on it in that order with their
defaults, and the outputs are compared with ``groundtruth/``:

- tasks found against the truth, and the largest boundary error (frames);
- the rig: each camera's position and rotation error;
- every clock offset's error (the IMU's to the session clock, each camera's);
- the trajectory (``trajectory.tum``) in the world frame with no alignment:
  position and rotation RMSE and max, over the frames inside the tasks (what
  ``agrumi export`` delivers, and what the RMSE target is judged on) and over
  the whole session (its still start and the tail after the last task too);
- each task's verdict (``output/verdicts.json``) against its true position
  RMSE: a task marked ``ok`` whose true error is over 1 cm is a miss.

It prints each session's row, then the distributions (median, p90, worst), the
share of sessions within each target, and writes everything to a JSON.

    python benchmarks/sweep.py [--quick 20] [--paper 10] [--variants 5] [--seed0 100]
                               [--jobs 1] [--json sweep.json] [--keep DIR [--reuse]]
                               [--wind M_S] [--repeating-foliage]

The default seeds start at 100, away from the tests' fixed seeds. ``--wind``
and ``--repeating-foliage`` (issue 19) render every session of the sweep with
leaves swaying in that wind / with a repeating foliage texture; the rest of
each session is what its seed gives without them (same layout, motion, light
and clocks), so a sweep with and one without compare seed by seed. Their rows
are labelled ``quick+wind3``, ``quick+repeating`` and so on.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

#: (label, preset, simulate keyword arguments). The paper and occlusion
#: presets run with 2 apples instead of 3 to keep the sweep affordable on two
#: cores (rendering is most of its time); the chain is the same.
VARIANTS = {
    "quick": ("quick", {}),
    "paper": ("paper", {"n_tasks": 2}),
    "occlusion": ("occlusion", {"n_tasks": 2}),
    "cameras3": ("quick", {"n_external": 3}),
    "dropout": ("quick", {"finger_dropout": 0.2}),
    "storage-occluded": ("quick", {"storage_occluded": True}),
}
#: the issue's targets
TARGET_OFFSET_S = 0.002
TARGET_RMSE_M = {"paper": 0.003, "occlusion": 0.003, "quick": 0.005}
OK_MAX_TRUE_RMSE_M = 0.01


def scene_label(scene: dict | None) -> str:
    """The suffix of a variant's label for the scene options (``+wind3``, ``+repeating``)."""
    scene = scene or {}
    out = f"+wind{scene['wind']:g}" if scene.get("wind") else ""
    return out + ("+repeating" if scene.get("repeating_foliage") else "")


def run_one(variant: str, seed: int, root: Path, keep: bool, reuse: bool = False, from_stage: str = "segment",
            scene: dict | None = None) -> dict:
    """Simulate one session, run the chain on it, score it against its truth.
    ``scene``: the simulator's scene options (``wind``, ``repeating_foliage``)."""
    from agrumi.config import load_session
    from agrumi.evaluation import rig_errors, trajectory_errors
    from agrumi.io import read_json, read_rig_json, read_tum
    from agrumi.localize import run_localize
    from agrumi.rig import run_calibrate_rig
    from agrumi.segment import run_segment
    from agrumi.sim.session import simulate
    from agrumi.track import run_track

    preset, kw = VARIANTS[variant]
    kw = {**kw, **{k: v for k, v in (scene or {}).items() if v}}
    label = variant + scene_label(scene)
    d = root / f"{label}-{seed}"
    row: dict = {"variant": label, "preset": preset, "seed": seed}
    times = {}
    try:
        t0 = time.perf_counter()
        if not (reuse and (d / "groundtruth/events.json").is_file()):
            simulate(d, preset, seed=seed, overwrite=True, **kw)
            times["simulate"] = time.perf_counter() - t0
        s = load_session(d)
        truth_tasks = read_json(d / "groundtruth/events.json")["tasks"]
        stages = (("segment", lambda: run_segment(d)), ("calibrate-rig", lambda: run_calibrate_rig(d)),
                  ("localize", lambda: run_localize(d)), ("track", lambda: run_track(d)))
        first = [n for n, _ in stages].index(from_stage)
        for k, (name, fn) in enumerate(stages):
            t0 = time.perf_counter()
            if k >= first:
                res = fn()
            else:  # --from-stage: this stage's outputs from an earlier run
                res = previous_outputs(d, name)
            times[name] = time.perf_counter() - t0
            if name == "segment":
                found = res.tasks
                row["tasks_true"], row["tasks_found"] = len(truth_tasks), len(found)
                if len(found) == len(truth_tasks):
                    row["boundary_frames"] = int(max(max(abs(f.start_frame - t["start_frame"]), abs(f.end_frame - t["end_frame"]))
                                                     for f, t in zip(found, truth_tasks)))
            if name == "calibrate-rig":
                truth = read_rig_json(d / "groundtruth/rig.json")
                row["rig"] = {c: {"pos_mm": dp * 1e3, "rot_deg": dr}
                              for c, (dp, dr) in rig_errors(res.rig, {n: T for n, (T, _) in truth.items()}).items() if c != "cam0"}
        tr = res
        truth_rig = read_rig_json(d / "groundtruth/rig.json")
        imu_true = read_json(d / "groundtruth/imu.json")["time_offset_s"]
        off = tr.offsets
        row["offset_ms"] = {"imu": (off["imu"]["time_offset_s"] - imu_true) * 1e3}
        for c, (_, o_true) in truth_rig.items():
            e = off["cameras"].get(c, {})
            row["offset_ms"][c] = None if e.get("clock_offset_s") is None else (e["clock_offset_s"] - o_true) * 1e3
        row["dropped"] = {c: e["dropped"] for c, e in off["cameras"].items() if e.get("dropped")}
        row["ambiguous"] = off.get("warnings", [])
        t, xyz, q = read_tum(s.path(s.config.groundtruth.trajectory))
        ep, er, _, inside = trajectory_errors(tr.t, tr.T_world_cam, t, xyz, q)
        row["pos_rmse_mm"] = float(np.sqrt(np.mean(ep ** 2)) * 1e3)
        row["pos_max_mm"] = float(ep.max() * 1e3)
        row["rot_rmse_deg"] = float(np.sqrt(np.mean(er ** 2)))
        row["rot_max_deg"] = float(er.max())
        # each task's true error beside its verdict
        verdicts = read_json(d / "output/verdicts.json")["tasks"] if (d / "output/verdicts.json").is_file() else []
        tq = tr.t[inside]
        row["tasks"] = []
        in_task = np.zeros(len(tq), bool)
        for v in verdicts:
            m = (tq >= v["start_time"]) & (tq <= v["end_time"])
            in_task |= m
            true = float(np.sqrt(np.mean(ep[m] ** 2)) * 1e3) if m.any() else None
            row["tasks"].append({"index": v["index"], "verdict": v["verdict"], "reasons": v["reasons"], "true_rmse_mm": true})
        # what export delivers: the frames inside the tasks (the session's
        # still start and its tail after the last task are never exported)
        e_t = ep[in_task] if in_task.any() else ep
        row["task_pos_rmse_mm"] = float(np.sqrt(np.mean(e_t ** 2)) * 1e3)
        row["task_pos_max_mm"] = float(e_t.max() * 1e3)
    except Exception as e:  # a failed session is a row too: the sweep is about every session
        row["error"] = f"{type(e).__name__}: {e}"
        row["traceback"] = traceback.format_exc()
    row["times_s"] = times
    if not keep:
        shutil.rmtree(d, ignore_errors=True)
    return row


class _Previous:
    """A stage's result read back from its outputs (only what the scoring uses)."""

    def __init__(self, **kw) -> None:
        self.__dict__.update(kw)


def previous_outputs(d: Path, stage: str):
    from agrumi.io import read_json, read_rig_json

    if stage == "segment":
        tasks = [_Previous(**t) for t in read_json(d / "output/segments.json")["tasks"]]
        return _Previous(tasks=tasks)
    if stage == "calibrate-rig":
        return _Previous(rig={c: T for c, (T, _) in read_rig_json(d / "output/rig.json").items()})
    return None


def within(row: dict) -> dict[str, bool]:
    """Which of the issue's targets a session meets."""
    if "error" in row:
        return {"tasks": False, "offsets": False, "rmse": False, "verdict": False}
    offs = [v for v in row["offset_ms"].values() if v is not None]
    return {
        "tasks": row.get("tasks_found") == row.get("tasks_true"),
        "offsets": bool(offs) and max(abs(v) for v in offs) <= TARGET_OFFSET_S * 1e3 and not row["dropped"],
        "rmse": row["task_pos_rmse_mm"] <= TARGET_RMSE_M.get(row["preset"], 0.005) * 1e3,
        # no task marked ok whose true error exceeds 1 cm
        "verdict": not any(t["verdict"] == "ok" and (t["true_rmse_mm"] or 0) > OK_MAX_TRUE_RMSE_M * 1e3 for t in row["tasks"]),
    }


def flagged(row: dict) -> bool:
    """A session outside target must say so: some task not ok, or an ambiguity warning."""
    return "error" in row or bool(row["ambiguous"]) or any(t["verdict"] != "ok" for t in row["tasks"])


def fmt_row(r: dict) -> str:
    if "error" in r:
        return f"| {r['variant']} | {r['seed']} | failed: {r['error'][:120]} |"
    offs = ", ".join(f"{k} {v:+.1f}" if v is not None else f"{k} dropped" for k, v in r["offset_ms"].items())
    rig = ", ".join(f"{c} {e['pos_mm']:.0f}mm/{e['rot_deg']:.2f}deg" for c, e in r["rig"].items())
    verd = "".join({"ok": "o", "suspect": "s", "bad": "B"}[t["verdict"]] for t in r["tasks"]) or "-"
    true = ",".join(f"{t['true_rmse_mm']:.0f}" if t["true_rmse_mm"] is not None else "-" for t in r["tasks"])
    return (f"| {r['variant']} | {r['seed']} | {r.get('tasks_found')}/{r.get('tasks_true')} ({r.get('boundary_frames', '-')}) | {rig} | "
            f"{offs} | {r['task_pos_rmse_mm']:.1f} ({r['task_pos_max_mm']:.0f}) | {r['pos_rmse_mm']:.1f} ({r['pos_max_mm']:.0f}) | "
            f"{r['rot_rmse_deg']:.2f} | {verd} [{true}] |")


def pct(x, p):
    return float(np.percentile(x, p)) if len(x) else float("nan")


def summary(rows: list[dict]) -> str:
    out = ["", "| variant | sessions | task-frame pos RMSE median / p90 / worst (mm) | whole-session pos RMSE median / p90 / worst (mm) "
               "| max offset error median / p90 / worst (ms) "
               "| tasks all found | offsets within 2 ms | RMSE within target | no wrong ok | outside target but flagged |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    labels = list(dict.fromkeys(r["variant"] for r in rows))
    for variant in [v for v in VARIANTS if v in labels] + [v for v in labels if v not in VARIANTS] + ["all"]:
        rs = [r for r in rows if variant in ("all", r["variant"])]
        if not rs:
            continue
        good = [r for r in rs if "error" not in r]
        e = [r["task_pos_rmse_mm"] for r in good]
        es = [r["pos_rmse_mm"] for r in good]
        o = [max(abs(v) for v in r["offset_ms"].values() if v is not None) for r in good]
        w = [within(r) for r in rs]
        outside = [r for r, x in zip(rs, w) if not (x["offsets"] and x["rmse"])]
        share = lambda k: f"{sum(x[k] for x in w)}/{len(rs)}"  # noqa: E731
        out.append(f"| {variant} | {len(rs)} | {pct(e, 50):.2f} / {pct(e, 90):.2f} / {max(e, default=float('nan')):.2f} | "
                   f"{pct(es, 50):.2f} / {pct(es, 90):.2f} / {max(es, default=float('nan')):.2f} | "
                   f"{pct(o, 50):.2f} / {pct(o, 90):.2f} / {max(o, default=float('nan')):.2f} | {share('tasks')} | "
                   f"{share('offsets')} | {share('rmse')} | {share('verdict')} | {sum(flagged(r) for r in outside)}/{len(outside)} |")
    # how well the verdict predicts the true error, task by task
    tasks = [t for r in rows if "error" not in r for t in r["tasks"] if t["true_rmse_mm"] is not None]
    if tasks:
        out += ["", "| verdict | tasks | true position RMSE median / p90 / worst (mm) | over 1 cm |", "|---|---|---|---|"]
        for v in ("ok", "suspect", "bad"):
            e = [t["true_rmse_mm"] for t in tasks if t["verdict"] == v]
            if e:
                out.append(f"| {v} | {len(e)} | {pct(e, 50):.2f} / {pct(e, 90):.2f} / {max(e):.2f} | {sum(x > 10 for x in e)} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", type=int, default=20, help="quick-preset sessions")
    ap.add_argument("--paper", type=int, default=10, help="paper-preset sessions")
    ap.add_argument("--variants", type=int, default=5, help="sessions of each of occlusion, cameras3, dropout, storage-occluded")
    ap.add_argument("--only", nargs="*", default=None, help="run only these variants")
    ap.add_argument("--seed0", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=1, help="sessions at once (each stage already uses every core)")
    ap.add_argument("--json", type=Path, default=Path("sweep.json"))
    ap.add_argument("--keep", type=Path, default=None, help="keep the sessions in this folder")
    ap.add_argument("--reuse", action="store_true", help="with --keep: sessions already simulated there are not rendered again")
    ap.add_argument("--from-stage", default="segment", choices=["segment", "calibrate-rig", "localize", "track"],
                    help="with --reuse: run the chain from this stage on, the earlier stages' outputs kept from a previous run")
    ap.add_argument("--wind", type=float, default=0.0, help="every session with leaves swaying in this wind (m/s; 3: a gentle breeze)")
    ap.add_argument("--repeating-foliage", action="store_true", help="every session with the foliage texture one repeated tile")
    a = ap.parse_args()
    scene = {"wind": a.wind, "repeating_foliage": a.repeating_foliage}
    counts = {"quick": a.quick, "paper": a.paper, **{v: a.variants for v in ("occlusion", "cameras3", "dropout", "storage-occluded")}}
    jobs = [(v, a.seed0 + k) for v, n in counts.items() if a.only is None or v in a.only for k in range(n)]
    root = a.keep or Path(tempfile.mkdtemp(prefix="agrumi-sweep-"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"# sweep: {len(jobs)} sessions in {root}\n")
    print("| variant | seed | tasks (boundary frames) | rig error | offset errors (ms) | task-frame pos RMSE (max) mm "
          "| whole-session pos RMSE (max) mm | rot RMSE deg "
          "| verdicts [true task RMSE mm] |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        for row in pool.map(run_one, *zip(*jobs), [root] * len(jobs), [a.keep is not None] * len(jobs), [a.reuse] * len(jobs),
                             [a.from_stage] * len(jobs), [scene] * len(jobs)):
            rows.append(row)
            print(fmt_row(row), flush=True)
            a.json.write_text(json.dumps({"rows": rows}, indent=1))
    print(summary(rows))
    print(f"\n{len(rows)} sessions in {time.perf_counter() - t0:.0f} s")
    a.json.write_text(json.dumps({"rows": rows, "summary": summary(rows)}, indent=1))
    if a.keep is None:
        shutil.rmtree(root, ignore_errors=True)
    sys.exit(0)


if __name__ == "__main__":
    main()
