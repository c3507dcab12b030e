"""What the benchmark scripts share (run them from the repository: python benchmarks/NAME.py)."""

from __future__ import annotations

import statistics
import time


def timed(fn, repeat: int):
    """(median wall time of ``repeat`` calls, the last call's result)."""
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def demo_session(root, preset: str = "paper"):
    """A session made by ``agrumi demo`` (seed 0): simulated, segmented, rig
    calibrated with --refine, localized and tracked; returns its folder."""
    from agrumi.pipeline import run_demo

    return run_demo(root, preset=preset, seed=0).session
