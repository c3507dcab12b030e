"""``agrumi imu`` against GoPro's own parser (gpmfdemo) on the real clips in
../shared/data/gopro: sample counts, the largest value and time differences,
and the extraction time (median of --repeat).

    python benchmarks/gopro.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from common import timed

from agrumi.gopro import read_gopro_telemetry

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "gopro"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    ref = json.loads((DATA / "reference.json").read_text())
    print(f"# agrumi imu against gpmfdemo, median time of {a.repeat}\n")
    print("| clip | timing | stream | samples (agrumi / gpmfdemo) | max value difference | max time difference (ms) | rate (Hz) | time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for clip in ("karma", "max-heromode"):
        t_med, g = timed(lambda c=clip: read_gopro_telemetry(DATA / f"{c}.mp4"), a.repeat)
        for key, s in (("ACCL", g.imu.accel), ("GYRO", g.imu.gyro)):
            r = ref[f"{clip}/{key}"]
            vals = np.loadtxt(DATA / f"gpmfdemo_{clip}_{key}.csv", delimiter=",")
            t_ref = r["t0"] + np.arange(r["n"]) * (r["t1"] - r["t0"]) / r["n"]
            dv = np.abs(s.values - vals).max() if len(vals) == len(s.t_s) else float("nan")
            dt = np.abs(s.t_s - t_ref).max() * 1e3 if len(t_ref) == len(s.t_s) else float("nan")
            print(f"| {clip} | {g.timing} | {key} | {len(s.t_s)} / {r['n']} | {dv:.5f} | {dt:.4f} | {g.rates_hz[key]:.3f} | "
                  f"{t_med:.3f} |")


if __name__ == "__main__":
    main()
