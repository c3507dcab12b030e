"""The command line: errors are one line with exit code 1; --quiet is quiet;
the same seed gives the same session, byte for byte."""

from __future__ import annotations

import os
import subprocess
import sys

from builders import tree_digest as digest
from typer.testing import CliRunner

from agrumi.cli import app
from agrumi.io import read_tum

runner = CliRunner()


def test_same_seed_same_session_and_quiet_prints_nothing(tmp_path, occluded_session, quick_session):
    """`agrumi simulate --quiet` on one core prints nothing and writes exactly
    what the library wrote for the same arguments on every core; another seed
    gives another session. The shared session is on board only
    (conftest.occluded_session), so this is also `--onboard-only` end to end;
    test_simulator compares the external videos' bytes with one worker and two."""
    a = tmp_path / "a"
    one_core = lambda: os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # noqa: E731
    res = subprocess.run([sys.executable, "-m", "agrumi", "simulate", str(a), "--preset", "quick", "--seed", "3",
                          "--storage-occluded", "--onboard-only", "--quiet"], capture_output=True, text=True, preexec_fn=one_core)
    assert res.returncode == 0, res.stderr
    assert res.stdout == "" and res.stderr == ""
    da = digest(a)
    db = digest(occluded_session)
    assert "onboard/video.mp4" in da and "onboard/gripper_calibration.mp4" in da and "session.yaml" in da
    assert not any(k.startswith("external/") for k in da)
    assert da == db
    ta = read_tum(a / "groundtruth/trajectory.tum")[1]
    tq = read_tum(quick_session / "groundtruth/trajectory.tum")[1]
    n = min(len(ta), len(tq))
    assert abs(ta[:n] - tq[:n]).max() > 0.05


def test_bad_input_is_one_line_and_exit_1(tmp_path):
    """Bad arguments: one line on stderr naming what was wrong, no traceback."""
    for args, words in [
        (["simulate", str(tmp_path / "x"), "--preset", "bogus"], "unknown preset 'bogus'"),
        (["simulate", str(tmp_path / "x"), "--cameras", "9"], "Invalid value for '--cameras'"),
        (["simulate", str(tmp_path / "x"), "--onboard-size", "960 by 720"], "--onboard-size must be WIDTHxHEIGHT in pixels"),
        (["simulate", str(tmp_path / "x"), "--onboard-size", "961x720"], "both even, the height 240 to 1520"),
    ]:
        p = subprocess.run([sys.executable, "-m", "agrumi", *args], capture_output=True, text=True)
        assert p.returncode == 1
        assert p.stdout == ""
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0] and "Traceback" not in p.stderr, p.stderr


def test_existing_folder_is_not_overwritten(tmp_path):
    """simulate refuses a non-empty folder unless --overwrite, and leaves it untouched."""
    (tmp_path / "keep.txt").write_text("mine")
    res = runner.invoke(app, ["simulate", str(tmp_path), "--quiet"])
    assert res.exit_code == 1
    assert "already exists and is not empty" in res.output
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]
    res = runner.invoke(app, ["demo", str(tmp_path), "--quiet"])
    assert res.exit_code == 1 and "does not hold an agrumi demo session" in res.output
    assert (tmp_path / "keep.txt").read_text() == "mine"


def test_demo_reports_the_session_it_made(demo_result):
    """run_demo (the conftest session) returns the ground-truth tasks and the stages it ran."""
    assert (demo_result.session / "session.yaml").is_file()
    assert len(demo_result.tasks) == 2 and demo_result.tasks[0]["start_time"] == 0.0
    assert demo_result.stages[:2] == ["simulate", "load session"]
    assert demo_result.simulation.onboard_frames == len(read_tum(demo_result.session / "groundtruth/trajectory.tum")[0])
    assert demo_result.stages[-2:] == ["track", "evaluate"]
    ev = demo_result.evaluation
    assert set(ev.methods) == {"smoother", "eskf", "rl", "markers"} and len(ev.methods["smoother"]["tasks"]) == 2
    assert (demo_result.session / "output/figures/errors.png").is_file()


def test_a_session_is_reused_only_while_simulate_would_write_it_again(quick_session, tmp_path):
    """``agrumi demo`` skips the render when the folder holds, untouched, the
    session its arguments make: the same preset, options and seed, by this
    agrumi, every file simulate wrote there and unchanged, none added. The
    pipeline's output/ is not part of it. The shared session is read only:
    the folders a case changes are copies."""
    import shutil

    from builders import copy_session

    from agrumi.sim.session import MANIFEST, reusable_session
    from conftest import QUICK_SEED

    s = copy_session(quick_session, None, tmp_path / "s")  # its folders linked
    r = reusable_session(s, "quick", QUICK_SEED)
    assert r is not None and r.path == s and r.n_tasks == 2
    assert r.onboard_frames == len(read_tum(s / "groundtruth/trajectory.tum")[0])
    for preset, seed, options in (("quick", QUICK_SEED + 1, {}), ("paper", QUICK_SEED, {}), ("quick", QUICK_SEED, {"wind": 3.0}),
                                  ("quick", QUICK_SEED, {"onboard_size": (960, 720)})):
        assert reusable_session(s, preset, seed, **options) is None, (preset, seed, options)
    (s / "output").mkdir()
    (s / "output" / "anything.txt").write_text("the pipeline's, not the simulator's")
    assert reusable_session(s, "quick", QUICK_SEED) is not None
    # a changed file, an added one, a lost one, a manifest that is not one
    (s / "onboard").unlink()
    shutil.copytree(quick_session / "onboard", s / "onboard")
    assert reusable_session(s, "quick", QUICK_SEED) is not None
    data = bytearray((s / "onboard/imu_data.json").read_bytes())
    data[-3] = ord(" ") if data[-3] != ord(" ") else ord("\n")
    (s / "onboard/imu_data.json").write_bytes(bytes(data))
    assert reusable_session(s, "quick", QUICK_SEED) is None
    shutil.copy2(quick_session / "onboard/imu_data.json", s / "onboard/imu_data.json")
    (s / "onboard/notes.txt").write_text("mine")
    assert reusable_session(s, "quick", QUICK_SEED) is None
    (s / "onboard/notes.txt").unlink()
    (s / "onboard/gripper_calibration.mp4").unlink()
    assert reusable_session(s, "quick", QUICK_SEED) is None
    shutil.copy2(quick_session / "onboard/gripper_calibration.mp4", s / "onboard/gripper_calibration.mp4")
    assert reusable_session(s, "quick", QUICK_SEED) is not None
    (s / "groundtruth").unlink()
    shutil.copytree(quick_session / "groundtruth", s / "groundtruth")
    (s / MANIFEST).write_text("[1, 2")
    assert reusable_session(s, "quick", QUICK_SEED) is None


def test_demo_fresh_renders_again(quick_session, tmp_path, monkeypatch):
    """``--fresh`` renders even a session that could be reused; without it
    the render is skipped (the stages then run: a stand-in for the first one
    stops the demo there, so nothing is run for real)."""
    import agrumi.compiled
    import agrumi.pipeline
    import agrumi.stages
    from builders import copy_session

    from agrumi.errors import InputError
    from conftest import QUICK_SEED

    def simulate(*a, **k):
        raise InputError("the simulator was called")

    def run_if_needed(name, *a, **k):
        raise InputError(f"the stages began with {name}")

    monkeypatch.setattr(agrumi.pipeline, "simulate", simulate)
    monkeypatch.setattr(agrumi.stages, "run_if_needed", run_if_needed)
    monkeypatch.setattr(agrumi.compiled, "start_background_warm_up", lambda: None)  # no stage will need numba's kernels
    s = copy_session(quick_session, None, tmp_path / "s")
    (s / "output" / "slam-mono").mkdir(parents=True)
    (s / "output" / "slam-mono" / "camera_trajectory.csv").write_text("an earlier run's")
    for flags, said in (([], "the stages began with segment"), (["--fresh"], "the simulator was called")):
        res = runner.invoke(app, ["demo", str(s), "--preset", "quick", "--seed", str(QUICK_SEED), "-q", *flags])
        assert res.exit_code == 1 and said in res.output, (flags, res.output)
        # reused: what an earlier run left in output/ is gone before the stages run, as with a new render
        assert list((s / "output").iterdir()) == []


def test_simulate_onboard_only_reaches_the_simulator_and_is_said(tmp_path, monkeypatch):
    """`agrumi simulate --onboard-only` asks the library for a session with no
    external camera and says so (the session itself: tests/test_slam.py's
    on-board-only test); without the flag it asks for the cameras."""
    import agrumi.sim.session
    from agrumi.sim.session import SimulationResult

    asked = []

    def simulate(out, preset, **k):
        asked.append(k["onboard_only"])
        return SimulationResult(out, 13.6, 2, 816, {} if k["onboard_only"] else {"cam0": 420, "cam1": 421})

    monkeypatch.setattr(agrumi.sim.session, "simulate", simulate)
    res = runner.invoke(app, ["simulate", str(tmp_path / "a"), "--onboard-only"])
    assert res.exit_code == 0 and "on-board 816 frames, no external camera." in " ".join(res.output.split()), res.output
    res = runner.invoke(app, ["simulate", str(tmp_path / "b")])
    assert res.exit_code == 0 and "cam0 420, cam1 421 frames." in " ".join(res.output.split()), res.output
    assert asked == [True, None]
