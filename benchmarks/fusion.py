"""Accuracy and time of ``agrumi track`` for every method on one session.

Needs a session that has been through segment, calibrate-rig and localize
(``agrumi demo`` leaves one; without SESSION the paper preset is simulated and
run through them). Errors are in the world frame, with no alignment, against
groundtruth/trajectory.tum; the clock offsets against the simulator's.

    python benchmarks/fusion.py [SESSION] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from agrumi.config import load_session
from agrumi.evaluation import trajectory_errors
from agrumi.formats import read_json, read_rig_json, read_tum
from agrumi.track import METHODS, run_track


def prepare(root: Path) -> Path:
    from agrumi.pipeline import run_demo

    return run_demo(root, preset="paper", seed=0).session


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.session or prepare(Path(tmp) / "paper")
        s = load_session(root)
        tg, xyz, q = read_tum(s.path(s.config.groundtruth.trajectory))
        print(f"# track benchmark on {root.name}, median time of {a.repeat}\n")
        print("| method | position RMSE (mm) | max (mm) | rotation RMSE (deg) | max (deg) | time (s) |")
        print("|---|---|---|---|---|---|")
        for method in sorted(METHODS, key=lambda m: m == "smoother"):
            times = []
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                r = run_track(root, method=method)
                times.append(time.perf_counter() - t0)
            ep, er, _, _ = trajectory_errors(r.t, r.T_world_cam, tg, xyz, q)
            print(f"| {method} | {np.sqrt(np.mean(ep ** 2)) * 1e3:.2f} | {ep.max() * 1e3:.1f} | "
                  f"{np.sqrt(np.mean(er ** 2)):.3f} | {er.max():.2f} | {statistics.median(times):.2f} |")
        imu = read_json(root / "groundtruth/imu.json")
        cams = read_rig_json(root / "groundtruth/rig.json")
        off = r.offsets
        print("\n| clock | estimate (ms) | std (ms) | truth (ms) | error (ms) |")
        print("|---|---|---|---|---|")
        rows = [("IMU", off["imu"]["time_offset_s"], off["imu"]["std_s"], imu["time_offset_s"])]
        rows += [(c, v["clock_offset_s"], v["std_s"], cams[c][1]) for c, v in off["cameras"].items() if v["clock_offset_s"] is not None]
        for name, est, std, true in rows:
            sd = f"{std * 1e3:.2f}" if std is not None else "-"
            print(f"| {name} | {est * 1e3:.2f} | {sd} | {true * 1e3:.2f} | {(est - true) * 1e3:+.2f} |")
        g = np.asarray(off["gravity_world_m_s2"])
        print(f"\ngravity: {np.round(g, 3).tolist()} m/s^2, truth {np.round(imu['gravity_world_m_s2'], 3).tolist()}, "
              f"error {np.linalg.norm(g - imu['gravity_world_m_s2']):.3f} m/s^2")


if __name__ == "__main__":
    main()
