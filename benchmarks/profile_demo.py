"""Where ``agrumi demo``'s time goes: wall and CPU time of each stage, before and after.

Each version runs the demo's steps as a user would run them one by one, each
stage its own ``agrumi`` process (so start-up is counted where a user pays it):
``simulate``, ``segment``, ``calibrate-rig --refine``, ``localize``, ``track``,
``evaluate``. CPU time is the process's and its workers' (getrusage of the
children). With ``--fresh-numba`` (the default) each version compiles its numba
functions into an empty cache, as on a fresh install; the stage that first
needs them pays the compile.

After the per-stage runs, each version's whole ``agrumi demo`` is timed too
(one process, numba into an empty cache: what a first run after an install
costs), and the current demo's own per-step table is printed.

    python benchmarks/profile_demo.py [--preset paper] [--baseline /path/to/old/checkout]

``--baseline`` is a checkout of an older agrumi (its ``src/`` goes first on
PYTHONPATH); both versions run in the same invocation, stage by stage (each
stage by both before the next, their order alternating), so the ratios
compare like with like. It prints Markdown tables (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def stage_commands(session: Path, preset: str, seed: int) -> list[tuple[str, list[str]]]:
    s = str(session)
    return [
        ("simulate", ["simulate", s, "--preset", preset, "--seed", str(seed)]),
        ("segment", ["segment", s]),
        ("calibrate-rig", ["calibrate-rig", s, "--refine"]),
        ("localize", ["localize", s]),
        ("track", ["track", s]),
        ("evaluate", ["evaluate", s]),
    ]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_timed(args: list[str], src: Path, numba_cache: Path, log, quiet: bool = True) -> tuple[float, float]:
    """(wall s, CPU s) of ``python -m agrumi ARGS`` with ``src`` first on the path."""
    env = dict(os.environ, PYTHONPATH=str(src), NUMBA_CACHE_DIR=str(numba_cache))
    c0, w0 = _children_cpu(), time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "agrumi", *args] + (["--quiet"] if quiet else []), env=env, stdout=log,
                       stderr=subprocess.STDOUT)
    wall, cpu = time.perf_counter() - w0, _children_cpu() - c0
    if p.returncode != 0:
        raise SystemExit(f"agrumi {' '.join(args)} failed (exit {p.returncode}); see {log.name}")
    return wall, cpu


def profile(versions: list[tuple[str, Path]], preset: str, seed: int, root: Path, fresh_numba: bool, log) -> dict:
    """{label: [(stage, wall s, CPU s)]}: each stage run by every version
    before the next stage, the versions' order alternating from stage to stage,
    so that a machine that gets busier or quieter meanwhile weighs on both alike."""
    rows: dict[str, list] = {label: [] for label, _ in versions}
    for k, (name, _) in enumerate(stage_commands(root, preset, seed)):
        for label, src in versions if k % 2 == 0 else versions[::-1]:
            work = root / label
            work.mkdir(exist_ok=True)
            cache = work / "numba-cache" if fresh_numba else Path(os.environ.get("NUMBA_CACHE_DIR", work / "numba-cache"))
            args = dict(stage_commands(work / "session", preset, seed))[name]
            wall, cpu = run_timed(args, src, cache, log)
            rows[label].append((name, wall, cpu))
            print(f"  {label}: {name} {wall:.1f} s wall, {cpu:.1f} s CPU", file=sys.stderr)
    return rows


def print_stage_table(results: dict, args) -> None:
    print(f"\n{args.preset} preset, seed {args.seed}, {os.cpu_count()} cores; each stage its own process"
          + (", numba compiled into an empty cache" if args.fresh_numba else "") + "\n")
    labels = list(results)
    head = ["stage"] + [f"{lab} wall (s)" for lab in labels] + [f"{lab} CPU (s)" for lab in labels]
    if len(labels) == 2:
        head += ["wall after/before"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    names = [n for n, _, _ in results[labels[-1]]]
    for i, name in enumerate(names + ["total"]):
        cells = [name]
        vals = []
        for lab in labels:
            rows = results[lab]
            w = sum(r[1] for r in rows) if name == "total" else rows[i][1]
            vals.append((w, sum(r[2] for r in rows) if name == "total" else rows[i][2]))
        cells += [f"{w:.1f}" for w, _ in vals] + [f"{c:.1f}" for _, c in vals]
        if len(labels) == 2:
            cells.append(f"{vals[1][0] / vals[0][0]:.2f}")
        print("| " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline", type=Path, help="checkout of an older agrumi to compare with")
    ap.add_argument("--no-fresh-numba", dest="fresh_numba", action="store_false",
                    help="reuse the numba cache (default: compile into an empty cache, as a fresh install does)")
    ap.add_argument("--no-demo", dest="demo", action="store_false", help="skip timing the whole agrumi demo")
    ap.add_argument("--no-stages", dest="stages", action="store_false", help="skip the stage-by-stage runs")
    args = ap.parse_args()

    versions = [("after", REPO / "src")]
    if args.baseline:
        versions.insert(0, ("before", args.baseline.resolve() / "src"))
    results = {}
    with tempfile.TemporaryDirectory(prefix="agrumi-profile-") as d:
        log = open(Path(d) / "commands.log", "w")
        if args.stages:
            results = profile(versions, args.preset, args.seed, Path(d), args.fresh_numba, log)
        demo, steps = {}, ""
        if args.demo:
            # each version's whole demo (one process), numba into an empty cache: a first run
            for label, src in versions:
                work = Path(d) / f"demo-{label}"
                work.mkdir()
                with open(work / "demo.log", "w") as dlog:
                    demo[label] = run_timed(["demo", str(work / "session"), "--preset", args.preset, "--seed", str(args.seed)],
                                            src, work / "numba-cache", dlog, quiet=False)
                print(f"  {label}: demo {demo[label][0]:.1f} s wall, {demo[label][1]:.1f} s CPU", file=sys.stderr)
                text = (work / "demo.log").read_text()
                if label == "after" and "Time per step" in text:
                    steps = text[text.index("Time per step"):]
        log.close()

    if results:
        print_stage_table(results, args)
    for label, (wall, cpu) in demo.items():
        print(f"\nThe whole `agrumi demo` ({label}, one process): {wall:.1f} s wall, {cpu:.1f} s CPU"
              + (" (numba compiled into an empty cache)" if args.fresh_numba else ""))
    if len(demo) == 2:
        print(f"\nagrumi demo, after / before: {demo['after'][0] / demo['before'][0]:.2f} (wall)")
    if steps:
        print("\nThe after demo's own table (`agrumi demo` prints it):\n\n```\n" + steps.rstrip() + "\n```")


if __name__ == "__main__":
    main()
