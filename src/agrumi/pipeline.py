"""``demo``: simulate a session and run every pipeline stage on it.

Each later stage adds itself here; the CLI only prints what this returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .config import load_session
from .errors import InputError
from .formats import read_json
from .progress import ProgressFn, no_progress
from .sim.session import SimulationResult, simulate


@dataclass
class DemoResult:
    session: Path
    simulation: SimulationResult
    tasks: list[dict]
    stages: list[str] = field(default_factory=list)


def _is_agrumi_session(path: Path) -> bool:
    y = path / "session.yaml"
    return y.is_file() and "written by agrumi" in y.read_text()[:400]


def run_demo(
    out_dir: str | Path = "agrumi-demo",
    preset: str = "paper",
    seed: int = 0,
    progress: ProgressFn = no_progress,
) -> DemoResult:
    """Simulate a ``preset`` session into ``out_dir`` and run the pipeline on it.

    A folder that already holds a simulated session is replaced; any other
    non-empty folder is left alone and reported."""
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not _is_agrumi_session(out):
        raise InputError(f"{out}: exists and does not hold an agrumi demo session; choose another folder")
    sim = simulate(out, preset, seed=seed, overwrite=True, progress=progress)
    session = load_session(out)
    stages = ["simulate", "load session"]
    gt = session.config.groundtruth
    tasks = read_json(session.path(gt.events))["tasks"] if gt and gt.events else []
    return DemoResult(out, sim, tasks, stages)
