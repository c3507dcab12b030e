"""Time, size and peak memory of ``agrumi view`` on a paper-preset session.

Each recording is written by ``agrumi view SESSION --save FILE --quiet`` in
its own process, so its peak resident memory is its own (``ru_maxrss`` of the
child): at the defaults (every 2nd frame, 640 px), at full rate (every
frame, 640 px) and at full rate and full size. The baseline, in the same
run: decoding every video of the session alone with PyAV, the floor of any
recording. Without SESSION, a paper-preset session is made first with
``agrumi demo``'s pipeline (seed 0), so that every stage's outputs are there
to record. ``--screenshot FILE`` also saves the viewer's picture of the
recording at the defaults (Rerun's headless viewer; it needs a graphics
adapter: a GPU, or Mesa's software Vulkan driver lavapipe).

    python benchmarks/view.py [SESSION] [--repeat 1] [--screenshot docs/viewing.jpg]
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

from agrumi.config import load_session
from agrumi.video import VideoReader

SETTINGS = (("defaults (--every 2 --max-res 640)", []), ("full rate (--every 1)", ["--every", "1"]),
            ("full rate, full size (--every 1 --max-res 0)", ["--every", "1", "--max-res", "0"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--screenshot", type=Path, help="save the viewer's picture of the default recording here")
    ap.add_argument("--at", type=float, default=9.0, help="the screenshot's session time (s)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.session or demo_session(Path(tmp) / "paper")
        s = load_session(root)
        videos = [s.path(s.config.onboard.video)] + [s.path(c.video) for c in s.config.external_cameras.values()]

        def decode_all() -> int:
            n = 0
            for v in videos:
                with VideoReader(v) as r:
                    n += sum(1 for _ in r.frames())
            return n

        t_dec, n_frames = timed(decode_all, a.repeat)
        with VideoReader(videos[0]) as r:
            duration = r.n_frames / r.fps
        sizes = []
        for v in videos:
            with VideoReader(v) as r:
                sizes.append(f"{v.stem} {r.width}x{r.height} {r.fps:g} fps")
        print(f"# agrumi view on {root.name}: a {duration:.1f} s session, {n_frames} frames ({'; '.join(sizes)}), "
              f"median of {a.repeat}\n")
        print("| what | time (s) | .rrd (MB) | peak memory (MB) |")
        print("|---|---|---|---|")
        print(f"| decode every video alone (PyAV; baseline) | {t_dec:.1f} | - | - |")
        for k, (label, args) in enumerate(SETTINGS):
            out = Path(tmp) / f"session{k}.rrd"
            walls, peaks = [], []
            for _ in range(a.repeat):
                # a fresh interpreter per run: its peak is this run's alone
                code = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
                        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
                t0 = time.perf_counter()
                p = subprocess.run([sys.executable, "-c", code, sys.executable, "-m", "agrumi", "view", str(root),
                                    "--save", str(out), *args, "--quiet"], check=True, capture_output=True, text=True)
                walls.append(time.perf_counter() - t0)
                peaks.append(int(p.stdout.split()[-1]) / 1024)
            print(f"| agrumi view, {label} | {statistics.median(walls):.1f} | {out.stat().st_size / 1e6:.1f} | "
                  f"{statistics.median(peaks):.0f} |")
        if a.screenshot:
            screenshot(Path(tmp) / "session0.rrd", a.screenshot.resolve(), a.at)


def screenshot(rrd: Path, out: Path, at_s: float) -> None:
    """The headless viewer's picture of ``rrd`` at session time ``at_s``."""
    import cv2
    import rerun as rr

    v = rr.Viewer.spawn(headless=True, port=9890, hide_welcome_screen=True)
    try:
        v.open(str(rrd))
        time.sleep(8)  # the software renderer needs a moment for the first frames
        v.set_time("session_time", duration=at_s, play_state="paused")
        time.sleep(8)
        png = out.with_suffix(".png")
        v.save_screenshot(str(png))
    finally:
        v.quit()
    if out.suffix.lower() in (".jpg", ".jpeg"):
        cv2.imwrite(str(out), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 88])
        png.unlink()
    print(f"\nScreenshot at {at_s:g} s: {out}")


if __name__ == "__main__":
    main()
