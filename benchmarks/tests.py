"""How long the README's test command takes: this checkout against an older one, in the same run.

Each version's ``pytest`` runs in its own checkout (its ``pyproject.toml``'s
options, its ``tests/``, its ``src/`` first on PYTHONPATH, so the subprocesses
the tests start import it too), one after the other, as a user runs it: the
wall time from start to exit, the CPU time of pytest and everything it started
(getrusage of the children), and pytest's own summary line. Each run's numba
functions compile into an empty cache, as in CI's fresh clone. ``--serial`` adds
this checkout in one process (``pytest -n 0``), which separates what the
workers give from what the tests' own changes give. ``--per-file`` adds, for
this checkout's run, the CPU time of each test file (``benchmarks/plugins/pytest_cpu.py``;
a shared fixture is charged to the file that made it): what to make cheaper.

    python benchmarks/tests.py [--baseline /path/to/old/checkout [--baseline-last]] [--serial] [--per-file [N]]

It prints a Markdown table (docs/benchmarks.md, "The test suite").
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_suite(checkout: Path, extra: list[str], cpu_log: Path | None = None) -> tuple[float, float, str]:
    """(wall s, CPU s, pytest's last line) of ``pytest`` in ``checkout``; with
    ``cpu_log``, each test's CPU appended there (benchmarks/plugins/pytest_cpu.py)."""
    with tempfile.TemporaryDirectory(prefix="agrumi-numba-") as cache:
        env = dict(os.environ, PYTHONPATH=str(checkout / "src"), NUMBA_CACHE_DIR=cache)
        if cpu_log is not None:
            env.update(PYTHONPATH=f"{checkout / 'src'}{os.pathsep}{REPO / 'benchmarks' / 'plugins'}", AGRUMI_TEST_CPU_LOG=str(cpu_log))
            extra = [*extra, "-p", "pytest_cpu"]
        c0, w0 = _children_cpu(), time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *extra], cwd=checkout, env=env,
                           capture_output=True, text=True)
    wall, cpu = time.perf_counter() - w0, _children_cpu() - c0
    lines = [ln for ln in p.stdout.strip().splitlines() if re.search(r"\d+ (passed|failed)", ln)]
    # a failure is named, never only counted (pytest's -ra summary lines)
    for ln in p.stdout.splitlines():
        if ln.startswith(("FAILED ", "ERROR ")):
            print(f"  {checkout.name}: {ln[:300]}", file=sys.stderr, flush=True)
    return wall, cpu, (lines[-1].strip("= ") if lines else f"pytest exited {p.returncode}: {p.stderr.strip()[-200:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, help="a checkout of an older agrumi, timed first")
    ap.add_argument("--baseline-last", action="store_true",
                    help="time the baseline after this checkout instead: two runs in opposite orders show the machine's drift")
    ap.add_argument("--serial", action="store_true", help="also this checkout in one process (pytest -n 0)")
    ap.add_argument("--per-file", type=int, nargs="?", const=15, metavar="N",
                    help="the N test files (default 15) that cost this checkout's run the most CPU, and its costliest tests")
    a = ap.parse_args()
    runs = []
    if a.baseline:
        runs.append(("baseline", a.baseline.resolve(), []))
    runs.insert(len(runs) if not a.baseline_last else 0, ("this checkout", REPO, []))
    if a.serial:
        runs.append(("this checkout, one process (-n 0)", REPO, ["-n", "0"]))
    rows = []
    cpu_log = Path(tempfile.mkdtemp(prefix="agrumi-test-cpu-")) / "tests.jsonl" if a.per_file else None
    for name, checkout, extra in runs:
        print(f"running {name} ({checkout}) ...", file=sys.stderr, flush=True)
        wall, cpu, summary = run_suite(checkout, extra, cpu_log if name == "this checkout" else None)
        rows.append((name, wall, cpu, summary))
        print(f"  {wall:.0f} s wall, {cpu:.0f} s CPU: {summary}", file=sys.stderr, flush=True)
    load = os.getloadavg()[0]
    print(f"\n{os.cpu_count()} cores, load average {load:.1f} at the end\n")
    print("| version | wall (s) | wall (min) | CPU (s) | wall / this checkout's | pytest |")
    print("|---|---|---|---|---|---|")
    ref = next(r[1] for r in rows if r[0] == "this checkout")
    for name, wall, cpu, summary in rows:
        print(f"| {name} | {wall:.0f} | {wall / 60:.1f} | {cpu:.0f} | {wall / ref:.2f} | {summary} |")
    if cpu_log is not None:
        per_file_tables(cpu_log, a.per_file)


def per_file_tables(log: Path, n: int) -> None:
    """The costliest test files and tests by CPU, from pytest_cpu's log."""
    import json

    tests = [json.loads(ln) for ln in log.read_text().splitlines()] if log.exists() else []
    total = sum(t["cpu"] for t in tests) or 1.0
    files: dict[str, list[float]] = {}
    for t in tests:
        f = files.setdefault(t["test"].split("::")[0], [0.0, 0.0, 0])
        f[0] += t["cpu"]
        f[1] += t["wall"]
        f[2] += 1
    print(f"\nCPU per test file, this checkout ({len(tests)} tests, {total:.0f} CPU s in the tests):\n")
    print("| file | tests | CPU (s) | share | wall in its worker (s) |")
    print("|---|---|---|---|---|")
    for name, (cpu, wall, k) in sorted(files.items(), key=lambda kv: -kv[1][0])[:n]:
        print(f"| {name} | {k} | {cpu:.0f} | {cpu / total:.0%} | {wall:.0f} |")
    print("\nThe costliest tests (setup included: a shared fixture is charged to the test that made it):\n")
    print("| test | CPU (s) | wall (s) |")
    print("|---|---|---|")
    for t in sorted(tests, key=lambda t: -t["cpu"])[:n]:
        print(f"| {t['test']} | {t['cpu']:.0f} | {t['wall']:.0f} |")


if __name__ == "__main__":
    main()
