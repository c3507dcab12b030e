"""Accuracy and time of ``agrumi track`` for every method on one session.

Needs a session that has been through segment, calibrate-rig and localize
(without SESSION the paper preset is simulated and run through ``agrumi
demo``). Errors are in the world frame, with no alignment, against
groundtruth/trajectory.tum; the clock offsets against the simulator's. Three
tables per method:

1. ``agrumi track`` as a user runs it (clock offsets estimated), timed;
2. the fusion alone, given the true clock offsets;
3. the same with every camera's poses removed for 1 s in every 5 s (the
   occlusion issue's blackouts, made by deleting poses rather than rendering),
   with the largest error inside those gaps.

    python benchmarks/fusion.py [SESSION] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from agrumi.config import load_session
from agrumi.evaluation import trajectory_errors
from agrumi.formats import read_json, read_rig_json, read_tum
from agrumi.track import METHODS, CameraPoses, load_track_inputs, run_track, track_with

BLACKOUT_S, PERIOD_S = 1.0, 5.0


def prepare(root: Path) -> Path:
    from agrumi.pipeline import run_demo

    return run_demo(root, preset="paper", seed=0).session


def errors(r, truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ep, er, _, inside = trajectory_errors(r.t, r.T_world_cam, *truth)
    return ep, er, r.t[inside]


def row(name: str, ep: np.ndarray, er: np.ndarray, extra: str = "") -> str:
    return (f"| {name} | {np.sqrt(np.mean(ep ** 2)) * 1e3:.2f} | {ep.max() * 1e3:.1f} | "
            f"{np.sqrt(np.mean(er ** 2)):.3f} | {er.max():.2f} |{extra}")


def in_blackout(t: np.ndarray) -> np.ndarray:
    return (t % PERIOD_S) >= PERIOD_S - BLACKOUT_S


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    methods = sorted(METHODS, key=lambda m: m == "smoother")  # the default last: its files stay in output/
    with tempfile.TemporaryDirectory() as tmp:
        root = a.session or prepare(Path(tmp) / "paper")
        s = load_session(root)
        truth = read_tum(s.path(s.config.groundtruth.trajectory))
        imu = read_json(root / "groundtruth/imu.json")
        cams = {n: off for n, (_, off) in read_rig_json(root / "groundtruth/rig.json").items()}
        print(f"# track benchmark on {root.name}, median time of {a.repeat}\n")
        print("## agrumi track, clock offsets estimated\n")
        print("| method | position RMSE (mm) | max (mm) | rotation RMSE (deg) | max (deg) | time (s) |")
        print("|---|---|---|---|---|---|")
        for method in methods:
            times = []
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                r = run_track(root, method=method)
                times.append(time.perf_counter() - t0)
            ep, er, _ = errors(r, truth)
            print(row(method, ep, er, f" {statistics.median(times):.2f} |"))

        off = r.offsets
        print("\n| clock | estimate (ms) | std (ms) | truth (ms) | error (ms) |")
        print("|---|---|---|---|---|")
        rows = [("IMU", off["imu"]["time_offset_s"], off["imu"]["std_s"], imu["time_offset_s"])]
        rows += [(c, v["clock_offset_s"], v["std_s"], cams[c]) for c, v in off["cameras"].items() if v["clock_offset_s"] is not None]
        for name, est, std, true in rows:
            sd = f"{std * 1e3:.2f}" if std is not None else "-"
            print(f"| {name} | {est * 1e3:.2f} | {sd} | {true * 1e3:.2f} | {(est - true) * 1e3:+.2f} |")
        g, g_true = r.gravity, np.asarray(imu["gravity_world_m_s2"])
        tilt = np.degrees(np.arccos(-g_true[2] / np.linalg.norm(g_true)))
        print(f"\ngravity: {np.round(g, 3).tolist()} m/s^2, truth {np.round(g_true, 3).tolist()}, error "
              f"{np.linalg.norm(g - g_true):.3f} m/s^2 (world z is {tilt:.1f} deg from vertical)")
        b = np.loadtxt(root / "groundtruth/imu_biases.csv", delimiter=",", skiprows=1)
        for name, cols, unit in (("gyro_rad_s", slice(1, 4), "rad/s"), ("accel_m_s2", slice(4, 7), "m/s^2")):
            true = np.median(b[:, cols], axis=0)
            print(f"IMU {name.split('_')[0]} bias (median): {np.round(r.imu_bias[name], 5).tolist()} {unit}, truth "
                  f"{np.round(true, 5).tolist()}, error {np.linalg.norm(np.asarray(r.imu_bias[name]) - true):.5f}")

        inputs = load_track_inputs(root)
        known = {"imu": {"time_offset_s": imu["time_offset_s"]}, "cameras": {c: {"clock_offset_s": o} for c, o in cams.items()}}
        print("\n## fusion alone, true clock offsets\n")
        print("| method | position RMSE (mm) | max (mm) | rotation RMSE (deg) | max (deg) |")
        print("|---|---|---|---|---|")
        for method in methods:
            print(row(method, *errors(track_with(inputs, known, method), truth)[:2]))

        def blind(c: CameraPoses, o: float) -> CameraPoses:
            keep = ~in_blackout(c.t + o)
            return CameraPoses(c.t[keep], c.p[keep], c.R[keep], c.cov[keep], c.n_markers[keep])

        gapped = replace(inputs, cameras={c: blind(cp, cams[c]) for c, cp in inputs.cameras.items()})
        print(f"\n## true clock offsets, every camera's poses removed for {BLACKOUT_S:g} s in every {PERIOD_S:g} s\n")
        print("| method | position RMSE (mm) | max (mm) | rotation RMSE (deg) | max (deg) | max inside the gaps (mm) |")
        print("|---|---|---|---|---|---|")
        for method in methods:
            ep, er, t = errors(track_with(gapped, known, method), truth)
            print(row(method, ep, er, f" {ep[in_blackout(t)].max() * 1e3:.1f} |"))


if __name__ == "__main__":
    main()
