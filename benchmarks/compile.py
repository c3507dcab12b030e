"""numba's compile of agrumi's fusion kernels on a fresh install, before and
after, and what each gives at run time.

What a first `agrumi track` or `agrumi demo` pays once per install is
`agrumi.compiled.warm_up` into an empty numba cache. Each round runs it in a
fresh process per variant, alternately (the machine's load moves both alike):

- ``O3``: numba's default LLVM level, ``NUMBA_OPT=3`` (agrumi leaves a user's
  ``NUMBA_OPT`` as it is), which is what agrumi compiled with before;
- ``agrumi``: agrumi's own level for its kernels (``compiled.KERNEL_OPT_LEVEL``).

Then, in the same process with the cache it made, each method fuses the
synthetic session of ``fusion_speed.py`` (``--minutes``, one core, median of
``--repeat``), and a digest of every output array says whether the two
variants give the same results to the bit.

    python benchmarks/compile.py [--rounds 3] [--minutes 2] [--repeat 3]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

CHILD = r"""
import hashlib, json, os, resource, sys, time
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}) if hasattr(os, "sched_setaffinity") else None
sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[1])))
import numpy as np
t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
from agrumi.compiled import warm_up
warm_up()
out = {"compile_s": time.perf_counter() - t0, "compile_cpu_s": resource.getrusage(resource.RUSAGE_SELF).ru_utime - r0.ru_utime}
import dataclasses
import fusion_speed as fs
from agrumi import fusion
from agrumi.fusion_rl import fuse_rl
imu, meas, nm, T = fs.synthesize(float(sys.argv[2]))
tq = np.arange(0, T, 1 / fs.FRAME_HZ)
runs = {"smoother": lambda: fusion.fuse(imu, meas, tq, fs.UMI_GOPRO_T_IMU_CAM, nm),
        "eskf": lambda: fusion.fuse(imu, meas, tq, fs.UMI_GOPRO_T_IMU_CAM, nm, fusion.FusionOptions(smooth=False)),
        "rl": lambda: fuse_rl(imu, meas, tq, fs.UMI_GOPRO_T_IMU_CAM, nm)}
h = hashlib.sha256()
for name, f in runs.items():
    times = []
    for _ in range(int(sys.argv[3])):
        t0 = time.perf_counter()
        r = f()
        times.append(time.perf_counter() - t0)
    out[name] = sorted(times)[len(times) // 2]
    for fld in dataclasses.fields(r):
        v = getattr(r, fld.name)
        if isinstance(v, np.ndarray):
            h.update(np.ascontiguousarray(v).tobytes())
out["digest"] = h.hexdigest()[:16]
print(json.dumps(out))
"""

METHODS = ("smoother", "eskf", "rl")


def run(variant: str, minutes: float, repeat: int) -> dict:
    env = dict(os.environ)
    env.pop("NUMBA_OPT", None)
    if variant == "O3":
        env["NUMBA_OPT"] = "3"
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[v] = "1"
    with tempfile.TemporaryDirectory(prefix="agrumi-numba-") as cache:
        env["NUMBA_CACHE_DIR"] = cache
        p = subprocess.run([sys.executable, "-c", CHILD, os.path.abspath(__file__), str(minutes), str(repeat)],
                           env=env, capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    res: dict[str, list[dict]] = {"O3": [], "agrumi": []}
    for i in range(a.rounds):
        for v in res:
            res[v].append(run(v, a.minutes, a.repeat))
            r = res[v][-1]
            print(f"round {i + 1} {v}: compile {r['compile_s']:.1f} s, " +
                  ", ".join(f"{m} {r[m]:.2f} s" for m in METHODS), flush=True)
    med = {v: {k: statistics.median(r[k] for r in rs) for k in ("compile_s", "compile_cpu_s", *METHODS)}
           for v, rs in res.items()}
    digests = {r["digest"] for rs in res.values() for r in rs}
    print(f"\n# numba compile on a fresh cache, {a.rounds} rounds alternated; fusion of {a.minutes:g} min "
          f"on one core, median of {a.repeat}\n")
    print("| variant | compile wall (s) | compile CPU (s) | " + " | ".join(f"{m} (s)" for m in METHODS) + " |")
    print("|---|---|---|" + "---|" * len(METHODS))
    for v, m in med.items():
        print(f"| {v} | {m['compile_s']:.1f} | {m['compile_cpu_s']:.1f} | " +
              " | ".join(f"{m[k]:.2f}" for k in METHODS) + " |")
    o3, ag = med["O3"], med["agrumi"]
    print(f"\ncompile agrumi / O3: {ag['compile_s'] / o3['compile_s']:.2f}; run time agrumi / O3: " +
          ", ".join(f"{k} {ag[k] / o3[k]:.2f}" for k in METHODS))
    print(f"outputs identical to the bit across every run: {'yes' if len(digests) == 1 else 'NO: ' + ', '.join(sorted(digests))}")


if __name__ == "__main__":
    main()
