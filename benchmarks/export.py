"""Speed and peak memory of ``agrumi export`` on a paper-preset session.

Each export runs in its own process (``agrumi export ... --quiet``), so its
peak resident memory is its own (``ru_maxrss`` of the child). Images per
second are the episode frames over the wall time of the whole command
(reading the inputs, decoding, processing, encoding, writing). The baseline,
in the same run: decoding the same on-board video alone with PyAV, the floor
of any export, and the memory that holding every episode frame would need
(at the video's resolution and at the output's), which streaming avoids.

    python benchmarks/export.py [SESSION] [--repeat 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import demo_session, timed

from agrumi import io
from agrumi.config import load_session
from agrumi.video import VideoReader


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.session or demo_session(Path(tmp) / "paper")
        s = load_session(root)
        seg = io.read_json(s.output / "segments.json")
        frames = sum(t["end_frame"] - t["start_frame"] for t in seg["tasks"] if t["complete"])
        last = max(t["end_frame"] for t in seg["tasks"] if t["complete"])

        def decode_only() -> int:
            with VideoReader(s.path(s.config.onboard.video)) as r:
                n = 0
                for n, _ in enumerate(r.frames(threads=1), 1):
                    if n >= last:
                        break
                return n

        t_dec, _ = timed(decode_only, a.repeat)
        with VideoReader(s.path(s.config.onboard.video)) as r:
            w, h = r.width, r.height
        print(f"# export benchmark on {root.name}: {frames} episode frames ({w}x{h}), median of {a.repeat}\n")
        print("| what | time (s) | images/s | peak memory (MB) |")
        print("|---|---|---|---|")
        print(f"| decode the video alone (PyAV, one thread; baseline) | {t_dec:.2f} | {last / t_dec:.0f} | - |")
        for fmt, name in (("umi", "dataset.zarr.zip"), ("lerobot", "lerobot")):
            walls, peaks = [], []
            for _ in range(a.repeat):
                # a fresh interpreter per run: its peak is this run's alone
                code = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
                        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
                t0 = time.perf_counter()
                outp = subprocess.run([sys.executable, "-c", code, "agrumi", "export", str(root), "--format", fmt,
                                       "-o", str(Path(tmp) / name), "--quiet"], check=True, capture_output=True, text=True)
                walls.append(time.perf_counter() - t0)
                peaks.append(int(outp.stdout.split()[-1]) / 1024)
            wall = statistics.median(walls)
            size = sum(p.stat().st_size for p in (Path(tmp) / name).rglob("*") if p.is_file()) if fmt == "lerobot" \
                else (Path(tmp) / name).stat().st_size
            print(f"| agrumi export --format {fmt} ({size / 1e6:.1f} MB written) | {wall:.2f} | {frames / wall:.0f} | "
                  f"{statistics.median(peaks):.0f} |")
        print(f"\nHolding every episode frame would take {frames * w * h * 3 / 1e6:.0f} MB at {w}x{h} and "
              f"{frames * 224 * 224 * 3 / 1e6:.0f} MB at 224x224.")


if __name__ == "__main__":
    main()
