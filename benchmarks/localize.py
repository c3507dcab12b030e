"""Rig calibration and body-marker localization: accuracy and speed.

On a simulated session (default: the paper preset, seed 0):
- the rig from Nelder-Mead (the paper's method) and after ``--refine`` (bundle
  adjustment), against groundtruth/rig.json;
- per-frame pose errors of ``localize`` for 1, 2 and 3+ markers, and the
  average NEES of its covariances (with the true rig, so only PnP is judged);
- localize speed: agrumi's tracker against detecting every frame over the
  whole image, both on every core, in the same run (``localize_frames`` in
  this process); and the whole ``agrumi localize`` command in a subprocess,
  process start to exit, against real time: the real-time factor is the
  videos' duration (the cameras record at once: the longest) over the
  command's wall time, beside decoding alone (every frame of every camera,
  PyAV, FFmpeg's threads on every core, the luma plane as an array).

    python benchmarks/localize.py [SESSION] [--repeat 3] [--inprocess-repeat 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agrumi.config import load_session
from agrumi.evaluation import (
    nees,
    nees_bounds,
    rig_errors,
    trajectory_errors,
)
from agrumi.io import read_rig_json, read_tum
from agrumi.localize import localize_frames
from agrumi.rig import run_calibrate_rig
from agrumi.sim.session import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--inprocess-repeat", type=int, help="repeats of the in-process baseline/tracker table (default: --repeat)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.session or simulate(Path(tmp) / "paper", "paper", seed=0).path
        s = load_session(root)
        truth = {n: T for n, (T, _) in read_rig_json(root / "groundtruth/rig.json").items()}
        offsets = {n: o for n, (_, o) in read_rig_json(root / "groundtruth/rig.json").items()}
        cfg = s.config
        print(f"# rig and localize benchmark on {root}\n")
        print(f"tags: {', '.join(f'{n} id {c.tag.id} {c.tag.size_m * 100:.0f} cm' for n, c in cfg.external_cameras.items())}; "
              f"camera-to-other-tag distances: {', '.join(f'{d:.2f} m' for d in _tag_distances(truth, cfg))}\n")
        print("| method | camera | position error (mm) | rotation error (deg) | time (s) |")
        print("|---|---|---|---|---|")
        rigs = {}
        for name, refine in (("Nelder-Mead", False), ("Nelder-Mead + bundle adjustment", True)):
            t0 = time.perf_counter()
            r = run_calibrate_rig(root, refine=refine)
            dt = time.perf_counter() - t0
            rigs[name] = r
            for cam, (dp, dr) in rig_errors(r.rig, truth).items():
                if cam != "cam0":
                    print(f"| {name} | {cam} | {dp * 1e3:.2f} | {dr:.3f} | {dt:.1f} |")
        if rigs["Nelder-Mead + bundle adjustment"].refine:
            print(f"\nbundle adjustment: {rigs['Nelder-Mead + bundle adjustment'].refine}\n")

        t, xyz, q = read_tum(root / "groundtruth/trajectory.tum")
        for label, rig in (("calibrated rig (--refine)", rigs["Nelder-Mead + bundle adjustment"].rig), ("true rig", truth)):
            res = localize_frames(s, rig)
            print(f"\nlocalize with the {label}:\n")
            print("| markers | frames | position error median (mm) | p90 (mm) | rotation error median (deg) | p90 (deg) | mean NEES | 95 % bounds |")
            print("|---|---|---|---|---|---|---|---|")
            ep, er, e6, n, cov = [], [], [], [], []
            for cam in res.rows:
                tc, T, c, k, _ = res.posed(cam)
                a_, b_, c_, inside = trajectory_errors(tc + offsets[cam], T, t, xyz, q)
                ep.append(a_); er.append(b_); e6.append(c_); n.append(k[inside]); cov.append(c[inside])
            ep, er, e6, n, cov = map(np.concatenate, (ep, er, e6, n, cov))
            for lo, hi, name in ((1, 1, "1"), (2, 2, "2"), (3, 99, "3+"), (2, 99, ">= 2")):
                m = (n >= lo) & (n <= hi)
                if not m.any():
                    continue
                ne = nees(e6[m], cov[m])
                b = nees_bounds(int(m.sum()))
                print(f"| {name} | {m.sum()} | {np.median(ep[m]) * 1e3:.2f} | {np.percentile(ep[m], 90) * 1e3:.2f} | "
                      f"{np.median(er[m]):.3f} | {np.percentile(er[m], 90):.3f} | {ne.mean():.2f} | {b[0]:.2f}-{b[1]:.2f} |")

        frames = sum(len(rows) for rows in res.rows.values())
        duration = max(len(rows) / 30.0 for rows in res.rows.values())
        n_in = a.inprocess_repeat or a.repeat
        print("\n| localize | time (s), median of %d | frames/s (all cameras) | x real time |" % n_in)
        print("|---|---|---|---|")
        times = {}
        for label, tracker in (("baseline: whole image, every frame", False), ("agrumi: tracker", True)):
            ts = []
            for _ in range(n_in):
                t0 = time.perf_counter()
                localize_frames(s, truth, tracker=tracker)
                ts.append(time.perf_counter() - t0)
            times[label] = statistics.median(ts)
            print(f"| {label} | {times[label]:.2f} | {frames / times[label]:.1f} | {duration / times[label]:.2f} |")
        b, o = times.values()
        print(f"\nspeed-up over the baseline: {b / o:.2f}x")
        whole_command(root, s, a.repeat)


def whole_command(root: Path, s, repeat: int) -> None:
    """``agrumi localize`` as a user runs it, against real time and decoding alone."""
    import av

    from agrumi.video import VideoReader

    videos = [s.path(c.video) for c in s.config.external_cameras.values()]
    duration = 0.0
    for v in videos:
        with VideoReader(v) as r:
            duration = max(duration, len(r.index().pts) / r.fps)
    floors, commands = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for v in videos:
            with av.open(str(v)) as c:
                st = c.streams.video[0]
                st.thread_type = "AUTO"
                for frame in c.decode(st):
                    np.frombuffer(frame.planes[0], np.uint8)
        floors.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "agrumi", "localize", str(root), "-q"], check=True)
        commands.append(time.perf_counter() - t0)
    f, c = statistics.median(floors), statistics.median(commands)
    print(f"\n| whole command, {len(videos)} cameras, {duration:.1f} s of video (load average {os.getloadavg()[0]:.1f}) | "
          f"time (s), median of {repeat} | x real time |")
    print("|---|---|---|")
    print(f"| decoding alone | {f:.2f} | {duration / f:.2f} |")
    print(f"| agrumi localize (process start to exit) | {c:.2f} | {duration / c:.2f} |")
    print(f"\nper repeat (s): decoding {', '.join(f'{x:.2f}' for x in floors)}; command {', '.join(f'{x:.2f}' for x in commands)}")


def _tag_distances(truth, cfg) -> list[float]:
    out = []
    for i in truth:
        for j, c in cfg.external_cameras.items():
            if i != j:
                T_w_tag = truth[j] @ np.linalg.inv(c.tag.T_tag_cam.as_matrix())
                out.append(float(np.linalg.norm(T_w_tag[:3, 3] - truth[i][:3, 3])))
    return out


if __name__ == "__main__":
    main()
