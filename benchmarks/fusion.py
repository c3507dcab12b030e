"""Accuracy and time of ``agrumi track`` for every method, on the paper and the
occlusion presets.

Each session goes through ``agrumi demo`` (segment, calibrate-rig --refine,
localize), or give sessions that have. Errors are against
groundtruth/trajectory.tum in the world frame with no alignment, and after an
SE(3) alignment (Umeyama, as evo's ``--align``); the clock offsets against the
simulator's. Per session:

1. ``agrumi track`` as a user runs it (clock offsets estimated), timed, with
   the largest error inside the blackouts that groundtruth/events.json lists
   (the occlusion preset: every external camera blind 1 s in every 5 s);
2. the clock offsets, gravity and IMU biases against the truth;
3. the fusion alone, given the true clock offsets, and what robot_localization's
   choices cost (its gate, the omega x v term it lacks, its error against the
   time since the last pose).

    python benchmarks/fusion.py [SESSION ...] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from common import demo_session

from agrumi.config import load_session
from agrumi.evaluation import ape, interpolate_poses, trajectory_errors
from agrumi.io import read_json, read_rig_json, read_tum
from agrumi.fusion import ImuSamples
from agrumi.fusion_rl import RlOptions, fuse_rl
from agrumi.track import METHODS, load_track_inputs, measurements, run_track, track_with


def errors(r, truth, blackouts) -> str:
    ep, er, _, inside = trajectory_errors(r.t, r.T_world_cam, *truth)
    t = r.t[inside]
    p_true, R_true, _ = interpolate_poses(t, *truth)
    al = ape(p_true, R_true, r.T_world_cam[inside, :3, 3], r.T_world_cam[inside, :3, :3], "se3")
    ap, ar = al["translation_m"], al["rotation_deg"]
    gap = np.zeros(len(t), bool)
    for a, b in blackouts:
        gap |= (t >= a) & (t < b)
    in_gap = f"{ep[gap].max() * 1e3:.1f}" if gap.any() else "-"
    return (f"| {r.method} | {np.sqrt(np.mean(ep ** 2)) * 1e3:.2f} | {ep.max() * 1e3:.1f} | {np.sqrt(np.mean(er ** 2)):.3f} | "
            f"{er.max():.2f} | {np.sqrt(np.mean(ap ** 2)) * 1e3:.2f} | {np.sqrt(np.mean(ar ** 2)):.3f} | {in_gap} |")


HEADER = ("| method | position RMSE (mm) | max (mm) | rotation RMSE (deg) | max (deg) | SE(3)-aligned position RMSE (mm) "
          "| aligned rotation RMSE (deg) | max inside the blackouts (mm) |")


def report(root: Path, repeat: int) -> None:
    s = load_session(root)
    truth = read_tum(s.path(s.config.groundtruth.trajectory))
    blackouts = read_json(s.path(s.config.groundtruth.events)).get("blackouts_s", [])
    imu = read_json(root / "groundtruth/imu.json")
    cams = {n: off for n, (_, off) in read_rig_json(root / "groundtruth/rig.json").items()}
    methods = sorted(METHODS, key=lambda m: m == "smoother")  # the default last: its files stay in output/
    print(f"# track benchmark on {root.name} ({len(blackouts)} blackouts), median time of {repeat}\n")
    print("## agrumi track, clock offsets estimated\n")
    print(HEADER[:-2] + " | time (s) |")
    print("|---" * 9 + "|")
    for method in methods:
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            r = run_track(root, method=method)
            times.append(time.perf_counter() - t0)
        print(errors(r, truth, blackouts) + f" {statistics.median(times):.2f} |")

    off = r.offsets
    o_imu = off["imu"]["time_offset_s"]
    print("\n| clock | estimate (ms) | std (ms) | truth (ms) | error (ms) | error of the rates alone, before the attitude refinement (ms) |")
    print("|---|---|---|---|---|---|")
    rows = [("IMU", o_imu, off["imu"]["std_s"], imu["time_offset_s"], o_imu)]
    rows += [(c, v["clock_offset_s"], v["std_s"], cams[c], v["rates"]["relative_to_imu_s"] - o_imu)
             for c, v in off["cameras"].items() if v["clock_offset_s"] is not None]
    for name, est, std, true, rates in rows:
        sd = f"{std * 1e3:.2f}" if std is not None else "-"
        print(f"| {name} | {est * 1e3:.2f} | {sd} | {true * 1e3:.2f} | {(est - true) * 1e3:+.2f} | {(rates - true) * 1e3:+.2f} |")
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
    print(HEADER)
    print("|---" * 8 + "|")
    for method in methods:
        print(errors(track_with(inputs, known, method), truth, blackouts))
    rl_variants(inputs, known, truth)
    print()


def rl_variants(inputs, known: dict, truth) -> None:
    """What robot_localization's choices cost: its gate, the omega x v term, and
    how its error grows with the time since the last pose."""
    meas = measurements(inputs.cameras, known)
    imu = ImuSamples(inputs.imu.t - known["imu"]["time_offset_s"], inputs.imu.gyro, inputs.imu.accel)
    t = inputs.frame_times
    print("\n## rl variants, true clock offsets\n")
    print("| variant | position RMSE (mm) | max (mm) | rotation RMSE (deg) | poses used / gated |")
    print("|---|---|---|---|---|")
    for name, opt in (("pose gate 4.74 sigmas (agrumi's rl)", RlOptions()),
                      ("no gate (robot_localization's default)", RlOptions(pose_rejection_sigmas=np.inf)),
                      ("gate, with the omega x v term added", RlOptions(omega_cross_v=True))):
        f = fuse_rl(imu, meas, t, inputs.T_imu_cam, inputs.noise, opt)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        T[:, :3, 3], T[:, :3, :3] = f.p, f.R
        ep, er, _, inside = trajectory_errors(t, T, *truth)
        print(f"| {name} | {np.sqrt(np.mean(ep ** 2)) * 1e3:.2f} | {ep.max() * 1e3:.1f} | {np.sqrt(np.mean(er ** 2)):.3f} | "
              f"{f.accepted} / {f.rejected} |")
        if name.startswith("pose gate"):
            since = f.since_update[inside]
            bins = [(0, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, np.inf)]
            parts = [f"{a:g}-{b:g} s: {np.sqrt(np.mean(ep[(since >= a) & (since < b)] ** 2)) * 1e3:.1f} mm "
                     f"({int(((since >= a) & (since < b)).sum())} frames)" for a, b in bins if ((since >= a) & (since < b)).any()]
            gaps = np.diff(meas.t)
            by_since = ("\nrl's position RMSE by time since the last pose: " + "; ".join(parts)
                           + f". Gaps between poses over 0.2 s: {np.round(gaps[gaps > 0.2], 2).tolist()} s.\n")
    print(by_since)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="*", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        roots = a.sessions or [demo_session(Path(tmp) / p, p) for p in ("paper", "occlusion")]
        for root in roots:
            report(root, a.repeat)


if __name__ == "__main__":
    main()
