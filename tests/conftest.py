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


@pytest.fixture(scope="session")
def demo_result(tmp_path_factory):
    """The demo entry point run once on the quick preset (seed 1)."""
    from agrumi.pipeline import run_demo

    return run_demo(tmp_path_factory.mktemp("sessions") / "quick-seed1", preset="quick", seed=1)


@pytest.fixture(scope="session")
def quick_session(demo_result) -> Path:
    """A quick-preset session (seed 1) with ground truth."""
    return demo_result.session
