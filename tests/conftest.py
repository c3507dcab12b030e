"""Shared fixtures: one simulated quick session for the whole run, and the
read-only reference data in ../shared/data (tests using it skip without it).

The suite runs in pytest-xdist's workers (pyproject's addopts), one test file
per worker at a time. A session fixture would then be computed once per
worker, so the expensive ones are made once per run by whichever worker asks
first, under a file lock, and read back by the others (``_once``). Every test
treats them as read-only: a test that runs a stage works on a copy
(builders.copy_session), or it would race the tests reading them in the
other worker."""

from __future__ import annotations

import fcntl
import os
import pickle
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


# Hand measurements behind the sharing (2026-12-24, 2 cores): the renders'
# CPU by /usr/bin/time: quick seed 2 with dropout 37 s (2 cameras) and 42 s
# (3), seed 3 occluded 39 s; the suite's renders went from about 155 to 120
# CPU s. test_fusion_rl alone with an empty numba cache: 29 s, nearly all
# compiling the kernels the demo compiles. pytest with a warm numba cache:
# 6:20 in one process before; 4:34 with the workers, 5:02 and 5:30 once the
# ORB-SLAM3 mono-inertial test (about 25 s) was added.
# Later (2026-12-24, /usr/bin/time): the occluded session on board only 33 CPU s
# against 52 s with its two cameras, the on-board videos the same bytes; it is
# rendered twice a run (here and test_cli's one-core render).


def pytest_collection_modifyitems(session, config, items):
    """Order the files for xdist's workers: first the one that needs the most
    shared sessions (it makes them), then the files that need none, which
    the other worker runs meanwhile instead of waiting on a lock, then the
    rest. Files marked ``compiled`` call numba's fusion kernels,
    which the demo compiles in the background (an empty cache: 30 CPU s):
    they go with the rest, or both workers would compile the same kernels at
    once. Within a file the order is unchanged."""
    shared = ("demo_result", "dropout_session", "occluded_session")
    files: dict[str, list] = {}
    for it in items:
        files.setdefault(it.nodeid.split("::")[0], []).append(it)

    def needs(f):
        return {n for it in files[f] for n in shared if n in it.fixturenames}

    first = sorted(files, key=lambda f: -len(needs(f)))[:1]
    free = [f for f in files if f not in first and not needs(f) and not any(it.get_closest_marker("compiled") for it in files[f])]
    items[:] = [it for f in first + free + [f for f in files if f not in first and f not in free] for it in files[f]]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"reference data not found at {SHARED_DATA}")
    return SHARED_DATA


#: the quick session most tests share. The simulator varies the layout per
#: seed (docs/simulator.md); this one has its cameras 2.0 and 2.5 m away, so the
#: tests' tolerances hold with margin; benchmarks/sweep.py covers the spread.
QUICK_SEED = 10


def _once(tmp_path_factory, name: str, make):
    """``make(folder)`` run once per test run, its (picklable) result shared by
    every xdist worker: the first to ask makes it under a lock, the rest load it."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # one process: nothing to share
        return make(tmp_path_factory.mktemp(name))
    root = tmp_path_factory.getbasetemp().parent  # this run's folder, above every worker's own
    done = root / f"{name}.pickle"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not done.exists():
            folder = root / name
            folder.mkdir()
            tmp = done.with_suffix(".partial")
            tmp.write_bytes(pickle.dumps(make(folder)))
            tmp.rename(done)
    return pickle.loads(done.read_bytes())


@pytest.fixture(scope="session")
def demo_result(tmp_path_factory):
    """The demo entry point run once on the quick preset (QUICK_SEED)."""

    def make(root):
        import shutil

        from agrumi.pipeline import run_demo

        r = run_demo(root / f"quick-seed{QUICK_SEED}", preset="quick", seed=QUICK_SEED)
        # the outputs as the demo left them, for the tests of agrumi run's
        # records and for copies (a guard below checks that no test changed
        # the session's own)
        shutil.copytree(r.session / "output", root / "pristine-output")
        return r

    r = _once(tmp_path_factory, "sessions", make)
    yield r
    # the guard: every test left the shared session's outputs as the demo wrote them
    from builders import tree_digest

    now, then = tree_digest(r.session / "output"), tree_digest(r.session.parent / "pristine-output")
    changed = sorted(k for k in now.keys() | then.keys() if now.get(k) != then.get(k))
    assert not changed, f"a test changed {r.session / 'output'} ({', '.join(changed[:5])}): run stages on a copy (builders.copy_session)"


@pytest.fixture(scope="session")
def pristine_output(demo_result) -> Path:
    """``quick_session``'s output/ as the demo (the pipeline) wrote it."""
    return demo_result.session.parent / "pristine-output"


@pytest.fixture(scope="session")
def quick_session(demo_result) -> Path:
    """A quick-preset session (QUICK_SEED) with ground truth."""
    return demo_result.session


@pytest.fixture(scope="session")
def dropout_session(tmp_path_factory) -> Path:
    """Quick preset, seed 2, finger markers unreadable in 20 % of frames, three
    external cameras: test_segment segments it, test_rig calibrates its
    three-camera rig, test_slam trains a vocabulary on it. (The dropout
    touches only the on-board video: the external ones are those of seed 2
    with three cameras and none.) Read-only too."""

    def make(root):
        from agrumi.sim.session import simulate

        return simulate(root / "dropout", "quick", seed=2, finger_dropout=0.2, n_external=3).path

    yield from _read_only(_once(tmp_path_factory, "seg", make))


@pytest.fixture(scope="session")
def occluded_session(tmp_path_factory) -> Path:
    """Quick preset, seed 3, a leaf swaying in front of the storage marker,
    rendered by the library on every core: test_segment segments it,
    test_cli renders it again on one core and compares the bytes. On board
    only (simulate(onboard_only=True)): no test reads its external videos,
    whose bytes with one worker and with two test_simulator compares. Read-only."""

    def make(root):
        from agrumi.sim.session import simulate

        return simulate(root / "occluded", "quick", seed=3, storage_occluded=True, onboard_only=True).path

    yield from _read_only(_once(tmp_path_factory, "occluded", make))


def _read_only(path: Path):
    """Yield the session, then fail if a test wrote outputs into it."""
    yield path
    left = sorted(str(p.relative_to(path)) for p in (path / "output").rglob("*")) if (path / "output").exists() else []
    assert not left, f"a test wrote into the shared {path} ({', '.join(left[:5])}): run stages on a copy"
