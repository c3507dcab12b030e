"""numba's compiled kernels (fusion.py, fusion_rl.py): compiling them ahead of need.

numba compiles on first call and caches the machine code on disk
(``cache=True``), so a fresh install pays the compile once, in the first
``track`` and the first ``evaluate`` (the ``rl`` method): about 27 s of one
core in all (docs/benchmarks.md, "The compile, once per install").
``agrumi demo`` and ``agrumi run`` start ``warm_up`` in a background process
at their start instead: the compile then runs on whichever core the stages
before ``track`` leave idle (the rig's bundle adjustment, the clock search
are single-threaded), and ``track`` waits for it. With a warm
cache the background process only loads the cache and ends within seconds.

The kernels are compiled at LLVM's optimisation level 1 instead of numba's
default 3 (``light_optimisation``): the same machine code speed on these kernels
(scalar loops over small matrices, no fastmath, so no reordering of the
arithmetic) and the same results to the bit, for a quarter less compile time
(docs/benchmarks.md, "The compile, once per install").
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os

import numpy as np

#: LLVM's optimisation level for agrumi's fusion kernels. Level 3's extra
#: passes (vectorisers, more unrolling) found nothing to gain in these loops
#: over 3x3 to 18x18 matrices: benchmarks/compile.py gives the same speed at 1
#: and 0.74x the compile (at 0 the code runs 4-7x slower). The vocabulary's
#: kernels keep numba's level: at 1 their k-medians ran 1.8-1.9x slower for
#: 0.5 s less compile (hand runs, 200k descriptors). Other hand runs: at 0 the
#: fusion runs 4-7x slower (fusion_speed.py --cold, NUMBA_OPT=0); the
#: pre-integration rewritten element by element (the same arithmetic) saved
#: 2.5 s at 3 and nothing measurable at 1, so it was not kept. What is left
#: of the compile, by numba's per-function timers at 3: about 13 s of numba's
#: own typing and lowering, and LLVM re-optimising each top-level kernel with
#: its callees linked in (_eskf_forward 8 s, _rl_run 7 s)
KERNEL_OPT_LEVEL = 1


def _tiny_problem():
    """Two seconds of a gripper turning slowly: IMU at 200 Hz, poses at 30 Hz,
    typed as the stages type them (float64, C-contiguous)."""
    from .fusion import ImuSamples, NoiseModel, PoseMeasurements

    t_imu = np.arange(0.0, 2.0, 1 / 200)
    w = np.array([0.0, 0.0, 0.3])
    gyro = np.tile(w, (len(t_imu), 1))
    accel = np.tile([0.0, 0.0, 9.81], (len(t_imu), 1))
    t = np.arange(0.1, 1.9, 1 / 30)
    ang = w[2] * t
    R = np.zeros((len(t), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = np.cos(ang), -np.sin(ang), np.sin(ang), np.cos(ang), 1.0
    p = np.stack([0.01 * t, np.zeros_like(t), np.zeros_like(t)], 1)
    cov = np.tile(np.diag([1e-6] * 3 + [1e-5] * 3), (len(t), 1, 1))
    meas = PoseMeasurements(t, p, R, cov, np.zeros(len(t), np.int64))
    noise = NoiseModel(1e-3, 1e-2, 1e-5, 1e-4)
    return ImuSamples(t_imu, gyro, accel), meas, np.linspace(0.2, 1.8, 50), np.eye(4), noise


@contextlib.contextmanager
def light_optimisation():
    """Compile the numba kernels first called inside at ``KERNEL_OPT_LEVEL``.

    numba reads its optimisation level (``numba.core.config.OPT``) each time
    it optimises a function, so setting it for the extent of the first call
    (numba compiles on the first call, callees included) touches nothing else.
    A user's own ``NUMBA_OPT`` is left as it is. The cache keeps the machine
    code whatever level made it; a later call only loads it."""
    try:
        from numba.core import config
        level = type(config.OPT)(KERNEL_OPT_LEVEL)
    except (ImportError, AttributeError, TypeError):  # a numba without the setting: its default
        yield
        return
    if "NUMBA_OPT" in os.environ:
        yield
        return
    before = config.OPT
    config.OPT = level
    try:
        yield
    finally:
        config.OPT = before


def warm_up() -> None:
    """Call every compiled kernel once on a tiny problem, so that numba's cache
    holds them (or load them from it)."""
    from .fusion import FusionOptions, fuse
    from .fusion_rl import fuse_rl

    imu, meas, tq, T, noise = _tiny_problem()
    for smooth in (True, False):
        fuse(imu, meas, tq, T, noise, FusionOptions(smooth=smooth))
    fuse_rl(imu, meas, tq, T, noise)


class BackgroundWarmUp:
    """``warm_up`` in a spawned process; ``wait()`` before the first compiled call.
    A failed warm-up is no error: the stage then compiles as it would have."""

    def __init__(self) -> None:
        self._proc = mp.get_context("spawn").Process(target=warm_up, daemon=True, name="agrumi-numba-warm-up")
        self._proc.start()

    def wait(self) -> None:
        if self._proc is not None:
            self._proc.join()
            self._proc = None


_CURRENT: BackgroundWarmUp | None = None
_STARTED = False


def start_background_warm_up() -> None:
    """Start the warm-up, once per process (``agrumi run`` over many sessions
    starts one); ``wait_for_warm_up`` joins it."""
    global _CURRENT, _STARTED
    if not _STARTED:
        _STARTED = True
        try:
            _CURRENT = BackgroundWarmUp()
        except (OSError, AssertionError):  # no process to spare, or a daemonic pool worker may not
            _CURRENT = None                # have children: the first stage compiles, as without it


def wait_for_warm_up() -> None:
    """Wait for a warm-up started in this process, if any (the stages that call
    compiled code call this first, so nothing is compiled twice)."""
    global _CURRENT
    if _CURRENT is not None:
        _CURRENT.wait()
        _CURRENT = None
