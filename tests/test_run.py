"""``agrumi run``: one pipeline definition, records that make it resumable,
prerequisites the single-stage commands enforce, failure isolation, Ray."""

from __future__ import annotations

import shutil
import signal
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from builders import copy_session, run_agrumi

from agrumi.batch import run_sessions
from agrumi.cli import app
from agrumi.stages import ORDER, STAGES

TRACK_FILES = STAGES["track"].writes


@pytest.fixture
def pristine(quick_session, pristine_output):
    """A session's inputs and its outputs as the demo's pipeline wrote them."""
    return quick_session, pristine_output


def _copy(src, dst: Path, drop: tuple[str, ...] = ()) -> Path:
    """The session's inputs linked, its pristine outputs copied but for the stages in ``drop``."""
    return copy_session(src[0], src[1], dst, drop)


def _bytes(out: Path, names) -> dict[str, bytes]:
    return {n: (out / n).read_bytes() for n in names}


def test_demo_records_every_stage_and_run_skips_what_is_up_to_date(pristine, tmp_path):
    for name in ORDER:
        assert (pristine[1] / "records" / f"{name}.json").is_file(), name
    s = _copy(pristine, tmp_path / "s")
    t0 = time.perf_counter()
    [r] = run_sessions([s])
    assert r.failure is None and r.ran == [] and set(r.skipped.values()) == {"up to date"}, r
    assert time.perf_counter() - t0 < 30  # hashes, no decoding
    # a field only track reads: track reruns, and evaluate after it (its trajectory changed); nothing else
    cfg = yaml.safe_load((s / "session.yaml").read_text())
    cfg["onboard"]["imu"]["noise"]["gyro_noise_density"] *= 1.5
    (s / "session.yaml").write_text(yaml.safe_dump(cfg))
    [r] = run_sessions([s])
    assert r.failure is None and r.ran == ["track", "evaluate"], r
    assert r.tasks == 2 and sum(r.verdicts.values()) == 2 and len(r.task_verdicts) == 2 and set(r.stage_times) == set(ORDER)
    # and again: nothing to do
    [r] = run_sessions([s])
    assert r.ran == [], r


def test_a_stage_refuses_missing_or_stale_inputs_and_names_the_stage_to_run(pristine, tmp_path):
    s = _copy(pristine, tmp_path / "s")
    (s / "output" / "onboard_rotation.csv").unlink()
    r = CliRunner().invoke(app, ["track", str(s), "--quiet"])
    lines = r.output.strip().splitlines()
    assert r.exit_code == 1 and len(lines) == 1, r.output
    assert f"{s / 'output' / 'onboard_rotation.csv'}: not found; run 'agrumi segment {s}' first" in lines[0]
    shutil.copy(pristine[1] / "onboard_rotation.csv", s / "output")
    cfg = yaml.safe_load((s / "session.yaml").read_text())
    cfg["thresholds"]["max_fruit_size_m"] = 0.07
    (s / "session.yaml").write_text(yaml.safe_dump(cfg))
    r = CliRunner().invoke(app, ["track", str(s), "--quiet"])
    assert r.exit_code == 1 and "the 'segment' outputs are stale (session.yaml changed where it reads); run 'agrumi segment" in r.output


def test_a_failing_session_is_isolated_logged_and_exits_1(pristine, tmp_path):
    good = _copy(pristine, tmp_path / "good")
    bad = _copy(pristine, tmp_path / "bad", drop=("segment",))
    y = (bad / "session.yaml").read_text()
    (bad / "session.yaml").write_text(y.replace("video: onboard/video.mp4", "video: calibration/cam0_intrinsics.json", 1))
    r = CliRunner().invoke(app, ["run", str(tmp_path)])
    assert r.exit_code == 1, r.output
    log = (bad / "output" / "run.log").read_text()
    assert log.startswith("agrumi run in 'segment': ") and "not a readable video" in log and "Traceback" in log
    assert "not a readable video" in r.output and "up to date" not in r.output
    assert "task verdicts" in r.output and "good" in r.output and "bad" in r.output  # the summary table, a row per session
    assert (tmp_path / "agrumi-run-report.html").is_file() and (good / "output" / "report.html").is_file()
    [g, b] = run_sessions([good, bad])
    assert g.failure is None and g.ran == [] and b.failed_stage == "segment"


def test_a_killed_run_resumes_and_ends_with_the_same_bytes(pristine, tmp_path):
    ref = _bytes(pristine[1], TRACK_FILES)
    s = _copy(pristine, tmp_path / "s", drop=("track", "evaluate"))
    out = s / "output"
    # killed in the middle of track's final renames, then in the middle of evaluate's
    assert run_agrumi("run", str(s), env={"AGRUMI_KILL_AT": "commit:3"}) == -signal.SIGKILL
    assert not (out / "records" / "track.json").exists()
    t0 = time.monotonic()
    assert run_agrumi("run", str(s), kill_when=lambda: (out / "records" / "track.json").is_file() or time.monotonic() - t0 > 300) \
        == -signal.SIGKILL
    assert run_agrumi("run", str(s)) == 0
    assert _bytes(out, TRACK_FILES) == ref
    assert (out / "records" / "evaluate.json").is_file() and (out / "evaluation.json").is_file()
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []


def test_sessions_on_a_local_ray_instance_match_the_local_run_byte_for_byte(pristine, tmp_path):
    pytest.importorskip("ray")
    import ray

    ref = _bytes(pristine[1], TRACK_FILES)
    sessions = [_copy(pristine, tmp_path / f"s{k}", drop=("track", "evaluate")) for k in range(2)]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        runs = run_sessions(sessions, use_ray=True)
    finally:
        ray.shutdown()
    for s, r in zip(sessions, runs):
        assert r.failure is None and r.ran == ["track", "evaluate"], r
        assert _bytes(s / "output", TRACK_FILES) == ref


def test_two_sessions_at_once_share_the_cores_and_match_one_at_a_time(pristine, tmp_path):
    ref = (pristine[1] / "evaluation.json").read_bytes()
    sessions = [_copy(pristine, tmp_path / f"s{k}", drop=("evaluate",)) for k in range(2)]
    runs = run_sessions(sessions, jobs=2)
    assert [r.ran for r in runs] == [["evaluate"], ["evaluate"]] and all(r.failure is None for r in runs), runs
    for s in sessions:  # the reference's path is the only difference from the fixture's own evaluate
        assert (s / "output" / "evaluation.json").read_bytes() == ref.replace(str(pristine[0]).encode(), str(s).encode())


def test_localize_given_calibrate_rigs_detections_writes_what_it_finds_alone(pristine, tmp_path):
    """In one process (``agrumi run``, ``agrumi demo``) localize takes the body-marker
    detections calibrate-rig --refine made (``stages.handed_over``) instead of
    decoding again: the marker poses are byte for byte those it writes alone."""
    s = _copy(pristine, tmp_path / "s", drop=("localize",))
    assert run_agrumi("localize", str(s)) == 0
    assert (s / "output" / "marker_poses.csv").read_bytes() == (pristine[1] / "marker_poses.csv").read_bytes()
