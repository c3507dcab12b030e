"""``agrumi ape`` against evo (the standard tool, the baseline) on the same
files, and ``agrumi evaluate``'s per-task table on a session.

1. The real TUM RGB-D pair in ../shared/data/traj (freiburg1_xyz ground truth
   against RGBD-SLAM), SE(3) and Sim(3): every statistic from both tools, the
   largest difference, and the time of each (reading, association,
   alignment, APE; median of --repeat).
2. With SESSION (one that has been through demo or segment, localize and
   track): the per-task Markdown table and the time of ``agrumi evaluate``.

evo is GPL and a test-only dependency (``pip install -e '.[test]'``).

    python benchmarks/evaluate.py [SESSION] [--repeat 5]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import timed

from agrumi.evaluate import markdown_table, run_ape, run_evaluate

TRAJ = Path(__file__).resolve().parents[2] / "shared" / "data" / "traj"
STATS = ("rmse", "mean", "median", "std", "min", "max")


def evo_ape(ref: Path, est: Path, align: str) -> dict:
    from evo.core import metrics, sync
    from evo.tools import file_interface

    r = file_interface.read_tum_trajectory_file(str(ref))
    e = file_interface.read_tum_trajectory_file(str(est))
    r, e = sync.associate_trajectories(r, e, max_diff=0.01)
    e.align(r, correct_scale=align == "sim3")
    m = metrics.APE(metrics.PoseRelation.translation_part)
    m.process_data((r, e))
    return m.get_all_statistics()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    ref, est = TRAJ / "freiburg1_xyz-groundtruth.txt", TRAJ / "freiburg1_xyz-rgbdslam.txt"
    if ref.is_file():
        print(f"# agrumi ape against evo on {ref.name} / {est.name}, median time of {a.repeat}\n")
        print("| alignment | tool | " + " | ".join(f"{s} (m)" for s in STATS) + " | time (s) |")
        print("|---" * (len(STATS) + 3) + "|")
        for align in ("se3", "sim3"):
            t_ours, ours = timed(lambda: run_ape(ref, est, alignment=align)["translation_m"], a.repeat)
            t_evo, theirs = timed(lambda: evo_ape(ref, est, align), a.repeat)
            for tool, st, t in (("agrumi", ours, t_ours), ("evo", theirs, t_evo)):
                print(f"| {align} | {tool} | " + " | ".join(f"{st[s]:.6f}" for s in STATS) + f" | {t:.3f} |")
            diff = max(abs(ours[s] - theirs[s]) for s in STATS)
            print(f"| {align} | largest difference | {diff:.1e} | | | | | | evo / agrumi time: {t_evo / t_ours:.1f}x |")
        print()
    else:
        print(f"({TRAJ} not found: the evo comparison is skipped)\n")
    if a.session:
        t, res = timed(lambda: run_evaluate(a.session), 1)
        print(f"# agrumi evaluate on {a.session.name}: {t:.1f} s (every track method computed, figures drawn)\n")
        print(markdown_table(res))


if __name__ == "__main__":
    main()
