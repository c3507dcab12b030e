"""Rendering throughput of the simulator, for both presets.

For each preset it measures
- per camera, on one core: frames/s of the renderer alone (median over a
  sample of frames spread over the session) and of the H.264 encoder;
- the encoder's floor: a run of consecutive frames of each camera (what the
  encoder really sees: small changes between frames) encoded with the settings
  ``simulate()`` uses, as CPU seconds per recorded second summed over the
  session's videos. Real time on N cores needs the whole simulator under N
  CPU seconds per recorded second, so this says how much is left for
  rendering;
- the whole ``simulate()`` on every core: wall time against the session's
  duration (< 1 means faster than real time).

    python benchmarks/simulate.py [--presets quick paper] [--frames 60] [--clip 120] [--repeat 1]
    python benchmarks/simulate.py --baseline OLD_CHECKOUT [--presets ...] [--clip 120] [--repeat 3]

It prints a Markdown table (the one in docs/benchmarks.md). With
``--baseline``, only the renderers: each camera's ``--clip`` consecutive
frames rendered on one core by the old checkout's ``src/`` and by this one,
each in its own process, alternated ``--repeat`` times (median CPU ms per
frame, and their ratio per repeat), and whether the two gave the same frames
byte for byte (a sha256 of every frame).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from agrumi.camera import UMI_GOPRO_2_7K
from agrumi.sim import scene as sc
from agrumi.sim.external import ExternalRenderer
from agrumi.sim.motion import generate_motion
from agrumi.sim.onboard import OnboardRenderer
from agrumi.sim.presets import get_preset
from agrumi.sim.session import simulate
from agrumi.video import VideoWriter


def _cameras(preset_name: str, seed: int):
    """(the session's duration, [(camera, renderer, fps, (crf, encoder preset))]) with simulate()'s encoder settings."""
    p = get_preset(preset_name)
    rng = np.random.default_rng(seed)
    scene = sc.build_scene(rng, p.n_tasks, p.external_size, p.n_external)
    motion = generate_motion(rng, scene, p)
    cams = [("on-board", OnboardRenderer(UMI_GOPRO_2_7K.scaled(*p.onboard_size), scene, motion, p.onboard_fps, seed), p.onboard_fps, (18, "superfast"))]
    for rig in scene.rigs:
        cams.append((rig.name, ExternalRenderer(rig, scene, motion, -0.5, seed, fps=p.external_fps), p.external_fps, (20, "ultrafast")))
    return motion.duration, cams


def per_camera(preset_name: str, n: int, seed: int = 0) -> list[tuple[str, str, float, float]]:
    duration, cams = _cameras(preset_name, seed)
    rows = []
    for name, r, fps, (crf, enc_preset) in cams:
        total = int(duration * fps)
        idx = np.linspace(0, total - 1, n).astype(int)
        times, frames = [], []
        for i in idx:
            t0 = time.perf_counter()
            frames.append(r.render(int(i)))
            times.append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            with VideoWriter(Path(d) / "v.mp4", r.cam.width, r.cam.height, fps, crf, enc_preset) as w:
                for f in frames:
                    w.write(f)
            enc = (time.perf_counter() - t0) / len(frames)
        rows.append((name, f"{r.cam.width}x{r.cam.height}", 1.0 / statistics.median(times), 1.0 / enc))
    return rows


def _middle_clip(r, duration: float, fps: float, clip: int) -> tuple[list[np.ndarray], float]:
    """``clip`` consecutive frames of renderer ``r`` from the middle of the
    session, and the CPU seconds each took (one core)."""
    first = max(0, int(duration * fps) // 2 - clip // 2)
    t0 = time.process_time()
    frames = [r.render(first + k) for k in range(clip)]
    return frames, (time.process_time() - t0) / clip


def encoder_floor(preset_name: str, clip: int, seed: int = 0) -> list[tuple[str, float, float, float]]:
    """Per video: (camera, encode CPU s per frame, render CPU s per frame, fps), on
    ``clip`` consecutive frames from the middle of the session, one core."""
    duration, cams = _cameras(preset_name, seed)
    rows = []
    for name, r, fps, (crf, enc_preset) in cams:
        frames, render = _middle_clip(r, duration, fps, clip)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.process_time()
            with VideoWriter(Path(d) / "v.mp4", r.cam.width, r.cam.height, fps, crf, enc_preset) as w:
                for f in frames:
                    w.write(f)
            enc = (time.process_time() - t0) / clip
        rows.append((name, enc, render, fps))
    return rows


def render_clip(preset_name: str, clip: int, seed: int = 0) -> dict[str, tuple[float, str]]:
    """{camera: (render CPU s per frame, sha256 of the frames)} for ``clip``
    consecutive frames from the middle of the session, one core."""
    duration, cams = _cameras(preset_name, seed)
    out = {}
    for name, r, fps, _ in cams:
        frames, render = _middle_clip(r, duration, fps, clip)
        h = hashlib.sha256()
        for f in frames:
            h.update(f.tobytes())
        out[name] = (render, h.hexdigest())
    return out


def against_baseline(old: Path, presets: list[str], clip: int, repeat: int) -> None:
    """The renderers of ``old`` (a checkout) and of this one, alternated."""
    here = Path(__file__).resolve()
    runs = {"before": [], "after": []}
    for _ in range(repeat):
        for label, src in (("before", old / "src"), ("after", here.parents[1] / "src")):
            env = {**os.environ, "PYTHONPATH": str(src.resolve())}
            p = subprocess.run([sys.executable, str(here), "--render-json", "--presets", *presets, "--clip", str(clip)],
                               capture_output=True, text=True, env=env, check=True)
            runs[label].append(json.loads(p.stdout))
    print(f"| preset | camera | before CPU ms/frame | after CPU ms/frame | after / before (median of {repeat}) | same frames |")
    print("|---|---|---|---|---|---|")
    for p in presets:
        for cam in runs["after"][0][p]:
            b = [r[p][cam][0] for r in runs["before"]]
            a = [r[p][cam][0] for r in runs["after"]]
            same = all(r[p][cam][1] == runs["before"][0][p][cam][1] for r in runs["before"] + runs["after"])
            ratio = statistics.median(x / y for x, y in zip(a, b))
            print(f"| {p} | {cam} | {statistics.median(b) * 1e3:.2f} | {statistics.median(a) * 1e3:.2f} | {ratio:.2f} | "
                  f"{'yes' if same else 'NO'} |")


def whole_session(preset_name: str, repeat: int, seed: int = 0) -> tuple[float, float]:
    walls = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            res = simulate(Path(d) / "s", preset_name, seed=seed)
            walls.append(time.perf_counter() - t0)
    return statistics.median(walls), float(res.duration_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["quick", "paper"])
    ap.add_argument("--frames", type=int, default=60, help="frames sampled per camera")
    ap.add_argument("--clip", type=int, default=120, help="consecutive frames per camera for the encoder's floor")
    ap.add_argument("--repeat", type=int, default=1, help="whole-session runs per preset (median); with --baseline, rounds")
    ap.add_argument("--baseline", type=Path, help="an older checkout: compare its renderers with these (only that)")
    ap.add_argument("--render-json", action="store_true", help=argparse.SUPPRESS)  # one side of --baseline
    a = ap.parse_args()
    cv2.setNumThreads(1)  # one core for the per-camera figures
    if a.render_json:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
        print(json.dumps({p: render_clip(p, a.clip) for p in a.presets}))
        return
    if a.baseline:
        import agrumi

        print(f"# simulate benchmark, renderers against {a.baseline}: {platform.processor() or platform.machine()}, "
              f"agrumi from {Path(agrumi.__file__).parents[1]}\n")
        against_baseline(a.baseline, a.presets, a.clip, a.repeat)
        return
    print(f"# simulate benchmark: {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} cores, Python {sys.version.split()[0]}, OpenCV {cv2.__version__}\n")
    print("| preset | camera | resolution | render frames/s (1 core) | encode frames/s (1 core) |")
    print("|---|---|---|---|---|")
    for p in a.presets:
        for name, res, fps_r, fps_e in per_camera(p, a.frames):
            print(f"| {p} | {name} | {res} | {fps_r:.1f} | {fps_e:.1f} |")
    print("\n| preset | camera | encode CPU ms/frame | render CPU ms/frame | encode CPU s per recorded s | render CPU s per recorded s |")
    print("|---|---|---|---|---|---|")
    for p in a.presets:
        rows = encoder_floor(p, a.clip)
        for name, enc, ren, fps in rows:
            print(f"| {p} | {name} | {enc * 1e3:.1f} | {ren * 1e3:.1f} | {enc * fps:.2f} | {ren * fps:.2f} |")
        tot_e = sum(e * f for _, e, _, f in rows)
        tot_r = sum(r * f for _, _, r, f in rows)
        cores = len(os.sched_getaffinity(0))
        print(f"| {p} | **all videos** | | | **{tot_e:.2f}** | **{tot_r:.2f}** |")
        print(f"\n{p}: real time on {cores} cores allows {cores:.2f} CPU s per recorded second; the encoder alone takes "
              f"{tot_e:.2f} ({tot_e / cores:.0%}), leaving {cores - tot_e:.2f} for rendering, which takes {tot_r:.2f} here "
              f"({tot_r / max(cores - tot_e, 1e-9):.1f}x what is left).\n")
    print("\n| preset | session duration (s) | simulate wall time (s, all cores) | wall / duration |")
    print("|---|---|---|---|")
    for p in a.presets:
        wall, dur = whole_session(p, a.repeat)
        print(f"| {p} | {dur:.1f} | {wall:.1f} | {wall / dur:.2f} |")


if __name__ == "__main__":
    main()
