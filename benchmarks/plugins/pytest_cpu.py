"""A pytest plugin for ``benchmarks/tests.py --per-file`` (its own folder, so that
putting it on PYTHONPATH puts no benchmark script there): the CPU time of each
test, setup and teardown included, appended as a JSON line to the file named by
``AGRUMI_TEST_CPU_LOG``.

CPU is this process's (every thread: ORB-SLAM3's included) plus its children's
that ended during the test (subprocesses, worker pools): on 2 cores busy with
two xdist workers, CPU and not wall time says what a test costs the suite. A
fixture shared across tests is charged to the test that made it."""

from __future__ import annotations

import json
import os
import resource
import time

import pytest


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    c0, w0 = _cpu(), time.perf_counter()
    yield
    path = os.environ.get("AGRUMI_TEST_CPU_LOG")
    if path:
        row = {"test": item.nodeid, "cpu": _cpu() - c0, "wall": time.perf_counter() - w0}
        with open(path, "a") as f:  # one short line per write: the workers' lines do not interleave
            f.write(json.dumps(row) + "\n")
