"""Shared fixtures: one simulated quick session for the whole run, and the
read-only reference data in ../shared/data (tests using it skip without it)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"reference data not found at {SHARED_DATA}")
    return SHARED_DATA


#: the quick session most tests share. The simulator varies the layout per
#: seed (docs/simulator.md); this one has its cameras 2.0 and 2.5 m away, so the
#: tests' tolerances hold with margin; benchmarks/sweep.py covers the spread.
QUICK_SEED = 10


@pytest.fixture(scope="session")
def demo_result(tmp_path_factory):
    """The demo entry point run once on the quick preset (QUICK_SEED)."""
    import shutil

    from agrumi.pipeline import run_demo

    root = tmp_path_factory.mktemp("sessions")
    r = run_demo(root / f"quick-seed{QUICK_SEED}", preset="quick", seed=QUICK_SEED)
    # the outputs as the demo left them: other tests rerun stages on the shared
    # session (calibrate-rig without --refine, segment --clips), which tests of
    # agrumi run's records must not see
    shutil.copytree(r.session / "output", root / "pristine-output")
    return r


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
    """Quick preset, seed 2, finger markers unreadable in 20 % of frames,
    rendered by the library on every core (test_segment segments it,
    test_cli renders it again on one core and compares the bytes)."""
    from agrumi.sim.session import simulate

    return simulate(tmp_path_factory.mktemp("seg") / "dropout", "quick", seed=2, finger_dropout=0.2).path
