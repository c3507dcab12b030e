"""Reliability: a stage's outputs are all-or-nothing under SIGKILL, outputs
that cannot be written fail before the long work with one line, and usage
errors are one line. docs/reliability.md lists each case and its test."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from builders import run_agrumi

from agrumi.cli import app
from agrumi.segment import OUTPUTS as SEGMENT_OUTPUTS

TRACK_FILES = ("trajectory.tum", "tcp_trajectory.tum", "camera_trajectory.csv", "trajectory_quality.csv", "time_offsets.json",
               "verdicts.json")


def _copy_session(src: Path, dst: Path) -> Path:
    """The session's inputs linked (they are only read), its outputs copied as
    the demo's pipeline wrote them (conftest's pristine-output: other tests
    rerun stages on the shared session, which would make these stale)."""
    dst.mkdir()
    pristine = src.parent / "pristine-output"
    for p in src.iterdir():
        if p.name == "output":
            shutil.copytree(pristine if pristine.is_dir() else p, dst / "output", ignore=shutil.ignore_patterns("clips", "umi", ".*"))
        elif p.is_dir():
            (dst / p.name).symlink_to(p.resolve())
        else:
            shutil.copy2(p, dst / p.name)
    return dst


def _sentinel(out: Path, names) -> None:
    for n in names:
        (out / n).write_bytes(b"from the last complete run: " + n.encode())


def _state(out: Path, names) -> dict[str, str]:
    """Each output as 'old' (the sentinel), 'new' or 'missing'."""
    res = {}
    for n in names:
        p = out / n
        res[n] = "missing" if not p.exists() else ("old" if p.read_bytes().startswith(b"from the last complete run") else "new")
    return res


def _leftovers(out: Path) -> list[str]:
    return sorted(str(p.relative_to(out)) for p in out.rglob(".*"))


def _staging_started(out: Path, after_s: float = 0.0):
    t_seen = []

    def ready() -> bool:
        if not any(p.name.startswith(".staging.") for p in out.iterdir()):
            return False
        t_seen.append(time.monotonic())
        return t_seen[-1] - t_seen[0] >= after_s

    return ready


@pytest.mark.parametrize("stage,files", [("segment", SEGMENT_OUTPUTS), ("track", TRACK_FILES)])
def test_a_stage_killed_while_moving_its_outputs_is_finished_by_the_next_command(quick_session, tmp_path, stage, files):
    s = _copy_session(quick_session, tmp_path / "s")
    out = s / "output"
    _sentinel(out, files)
    # SIGKILL after the second of the final renames: two files new, the rest old on disk
    assert run_agrumi(stage, str(s), env={"AGRUMI_KILL_AT": "commit:2"}) == -signal.SIGKILL
    st = _state(out, files)
    assert sorted(st.values()).count("new") == 2, st
    assert any((p / "COMMIT").is_file() for p in out.glob(".staging.*"))
    # the next agrumi command on the session finishes the commit before it reads anything
    run_agrumi("check", str(s))
    assert set(_state(out, files).values()) == {"new"}
    assert _leftovers(out) == []


@pytest.mark.parametrize("stage,files,point", [("segment", SEGMENT_OUTPUTS, "staged"), ("segment", SEGMENT_OUTPUTS, "work"),
                                               ("localize", ("marker_poses.csv",), "work"), ("track", TRACK_FILES, "work")])
def test_a_stage_killed_before_its_commit_leaves_the_last_complete_set(quick_session, tmp_path, stage, files, point):
    s = _copy_session(quick_session, tmp_path / "s")
    out = s / "output"
    _sentinel(out, files)
    if point == "staged":  # every file written to the staging folder, none moved yet
        rc = run_agrumi(stage, str(s), env={"AGRUMI_KILL_AT": "staged"})
    elif stage in ("localize", "track"):  # killed half-way through the work, by its own progress (a timer missed it on a fast machine)
        rc = run_agrumi(stage, str(s), env={"AGRUMI_KILL_AT": "work:0.5"})
    else:  # in the middle of the detection, the staging folder made
        rc = run_agrumi(stage, str(s), kill_when=_staging_started(out, after_s=1.0))
    assert rc == -signal.SIGKILL
    assert set(_state(out, files).values()) == {"old"}
    run_agrumi("check", str(s))
    assert set(_state(out, files).values()) == {"old"}
    assert _leftovers(out) == []


def test_an_export_killed_while_writing_images_leaves_the_last_dataset_and_plans(quick_session, tmp_path):
    s = _copy_session(quick_session, tmp_path / "s")
    dataset = tmp_path / "d.zarr.zip"
    dataset.write_bytes(b"from the last complete run: dataset")
    (s / "output" / "umi").mkdir()
    _sentinel(s / "output" / "umi", ["dataset_plan.pkl"])
    rc = run_agrumi("export", str(s), "-o", str(dataset), kill_when=lambda: any(tmp_path.glob(".d.zarr.zip.*.tmp")))
    assert rc == -signal.SIGKILL
    assert dataset.read_bytes() == b"from the last complete run: dataset"
    assert _state(s / "output" / "umi", ["dataset_plan.pkl"]) == {"dataset_plan.pkl": "old"}
    # the next export removes the killed run's temporary dataset and staging folder, and succeeds
    assert run_agrumi("export", str(s), "-o", str(dataset)) == 0
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []
    assert _state(s / "output" / "umi", ["dataset_plan.pkl"]) == {"dataset_plan.pkl": "new"}
    assert _leftovers(s / "output") == []


# -- outputs that cannot be written: one line, before the long work ------------------------
def _one_line(r) -> str:
    lines = r.output.strip().splitlines()
    assert r.exit_code == 1 and len(lines) == 1 and "Traceback" not in r.output, r.output
    return lines[0]


def test_an_output_folder_that_is_a_file_fails_before_any_detection(quick_session, tmp_path, monkeypatch):
    import agrumi.segment

    s = _copy_session(quick_session, tmp_path / "s")
    shutil.rmtree(s / "output")
    (s / "output").write_text("not a folder")
    monkeypatch.setattr(agrumi.segment, "detect_video", lambda *a, **k: pytest.fail("detection ran before the output check"))
    line = _one_line(CliRunner().invoke(app, ["segment", str(s), "--quiet"]))
    assert f"{s / 'output'}: the output folder is a file; expected a folder" in line
    assert (s / "output").read_text() == "not a folder"


def test_an_output_folder_that_cannot_be_created_or_is_read_only_is_one_line(quick_session, tmp_path, monkeypatch):
    s = _copy_session(quick_session, tmp_path / "s")
    (tmp_path / "blocker").write_text("a file")
    y = (s / "session.yaml").read_text()
    (s / "session.yaml").write_text(y.replace("output_dir: output", f"output_dir: {tmp_path / 'blocker' / 'output'}"))
    assert f"output_dir: {tmp_path / 'blocker' / 'output'}" in (s / "session.yaml").read_text()
    line = _one_line(CliRunner().invoke(app, ["segment", str(s), "--quiet"]))
    assert f"{tmp_path / 'blocker'} is a file, not a folder" in line
    # a read-only disk (this machine has none to mount, so os.access and statvfs say so)
    (s / "session.yaml").write_text(y)
    real_access, real_statvfs = os.access, os.statvfs
    ro = s / "output"
    monkeypatch.setattr(os, "access", lambda p, m, **k: False if Path(p) == ro and m & os.W_OK else real_access(p, m, **k))

    class _RO:
        f_flag = os.ST_RDONLY

    monkeypatch.setattr(os, "statvfs", lambda p: _RO() if Path(p) == ro else real_statvfs(p))
    line = _one_line(CliRunner().invoke(app, ["track", str(s), "--quiet"]))
    assert f"cannot write the output in {ro} (read-only file system)" in line


def test_single_file_outputs_in_a_missing_folder_are_made_and_under_a_file_are_one_line(tmp_path):
    r = CliRunner().invoke(app, ["markers", "--pdf", str(tmp_path / "new" / "deeper" / "m.pdf"), "--quiet"])
    assert r.exit_code == 0 and (tmp_path / "new" / "deeper" / "m.pdf").stat().st_size > 1000
    (tmp_path / "f").write_text("x")
    line = _one_line(CliRunner().invoke(app, ["markers", "--pdf", str(tmp_path / "f" / "m.pdf"), "--quiet"]))
    assert f"{tmp_path / 'f' / 'm.pdf'}: cannot write the marker PDF: {tmp_path / 'f'} is a file, not a folder" in line


def test_imu_output_under_a_file_fails_before_the_telemetry_is_read(shared_data, tmp_path, monkeypatch):
    import agrumi.gopro

    (tmp_path / "f").write_text("x")
    monkeypatch.setattr(agrumi.gopro, "read_gopro_telemetry", lambda *a, **k: pytest.fail("telemetry read before the output check"))
    line = _one_line(CliRunner().invoke(app, ["imu", str(shared_data / "gopro" / "karma.mp4"), "-o", str(tmp_path / "f" / "i.json"),
                                              "--quiet"]))
    assert "cannot write the IMU JSON" in line and "is a file, not a folder" in line


def test_a_usage_error_is_one_line_exit_1_and_agrumi_debug_shows_clicks_report(tmp_path):
    for args, words in [(["track", str(tmp_path), "--max-imu-gap", "-1"], "Invalid value for '--max-imu-gap': -1 is not above 0"),
                        (["simulate"], "Missing argument"), (["nosuch"], "No such command 'nosuch'"),
                        (["export", str(tmp_path), "-o", "x", "--min-frames", "0"], "Invalid value for '--min-frames'")]:
        p = subprocess.run([sys.executable, "-m", "agrumi", *args], capture_output=True, text=True)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 1 and len(lines) == 1 and words in lines[0], p.stderr
    p = subprocess.run([sys.executable, "-m", "agrumi", "track", str(tmp_path), "--max-imu-gap", "-1"], capture_output=True,
                       text=True, env={**os.environ, "AGRUMI_DEBUG": "1"})
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) > 1


def test_agrumi_debug_shows_the_traceback_of_a_known_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "agrumi", "segment", str(tmp_path)], capture_output=True, text=True,
                       env={**os.environ, "AGRUMI_DEBUG": "1"})
    assert p.returncode == 1 and "Traceback" in p.stderr and "ConfigError" in p.stderr
    p = subprocess.run([sys.executable, "-m", "agrumi", "segment", str(tmp_path)], capture_output=True, text=True)
    assert p.returncode == 1 and "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_piped_output_is_whole_lines_without_progress_bars(quick_session, tmp_path):
    d = tmp_path / "a-folder-with-a-long-name-that-would-be-cut-at-eighty-columns-by-a-console-that-wraps"
    d.mkdir()
    for name in ("trajectory.tum",):
        shutil.copy(quick_session / "output" / name, d / "est.tum")
    shutil.copy(quick_session / "groundtruth" / "trajectory.tum", d / "ref.tum")
    p = subprocess.run([sys.executable, "-m", "agrumi", "ape", str(d / "ref.tum"), str(d / "est.tum"), "--json", str(d / "ape.json")],
                       capture_output=True, text=True, env={**os.environ, "COLUMNS": "80"})
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""  # no progress bars in a log
    lines = p.stdout.splitlines()
    assert any(line.split(" ")[0].isdigit() and "estimated poses matched" in line and "alignment se3" in line for line in lines), lines
    assert any(len(line) > 80 for line in lines)  # not hard-wrapped
    header = next(line for line in lines if "rmse" in line)
    assert all(w in header for w in ("rmse", "mean", "median", "std", "min", "max")), header


# -- consistency checks in the stages themselves ------------------------------------------
def _wrong_size_intrinsics(s: Path, quick_session: Path, w: int, h: int) -> Path:
    import json

    d = json.loads((quick_session / "calibration" / "cam1_intrinsics.json").read_text())
    d.update(image_width=w, image_height=h)
    bad = s / "cam1_wrong_size.json"
    bad.write_text(json.dumps(d))
    y = (s / "session.yaml").read_text()
    (s / "session.yaml").write_text(y.replace("intrinsics: calibration/cam1_intrinsics.json", f"intrinsics: {bad.name}"))
    return bad


@pytest.mark.parametrize("stage,size", [("calibrate-rig", (1280, 720)), ("localize", (800, 600))])
def test_a_stage_refuses_external_intrinsics_for_another_resolution(quick_session, tmp_path, stage, size):
    """cam1 calibrated at 1280x720 (same aspect) or 800x600 against its 800x450
    video: calibrate-rig exited 0 with a rig 1.8 m off; now it stops first."""
    s = _copy_session(quick_session, tmp_path / "s")
    # without records (files from an older agrumi): with them, localize would first say
    # that calibrate-rig is stale, since the intrinsics it was run with changed (tests/test_run.py)
    shutil.rmtree(s / "output" / "records")
    bad = _wrong_size_intrinsics(s, quick_session, *size)
    before = (s / "output" / "rig.json").read_bytes()
    line = _one_line(CliRunner().invoke(app, [stage, str(s), "--quiet"]))
    assert line.startswith(f"agrumi: error: {bad}: external_cameras.cam1.intrinsics: calibrated at {size[0]}x{size[1]} but the "
                           "video is 800x450"), line
    assert (s / "output" / "rig.json").read_bytes() == before


def test_track_refuses_an_imu_that_does_not_cover_the_video(quick_session, tmp_path):
    import json

    s = _copy_session(quick_session, tmp_path / "s")
    d = json.loads((quick_session / "onboard" / "imu_data.json").read_text())
    for stream in d["1"]["streams"].values():
        stream["samples"] = stream["samples"][: len(stream["samples"]) // 2]  # the first half of the clip only
    (s / "imu_half.json").write_text(json.dumps(d))
    y = (s / "session.yaml").read_text()
    (s / "session.yaml").write_text(y.replace("path: onboard/imu_data.json", "path: imu_half.json"))
    assert "path: imu_half.json" in (s / "session.yaml").read_text()
    line = _one_line(CliRunner().invoke(app, ["track", str(s), "--quiet"]))
    assert f"{s / 'imu_half.json'}: the IMU covers 0." in line and "expected the IMU to cover the video" in line


def test_errors_name_normalised_paths(quick_session, tmp_path):
    s = _copy_session(quick_session, tmp_path / "s")
    y = (s / "session.yaml").read_text()
    (s / "session.yaml").write_text(y.replace("video: onboard/video.mp4", "video: ../s/calibration/cam0_intrinsics.json"))
    line = _one_line(CliRunner().invoke(app, ["segment", str(s), "--quiet"]))
    assert f"{s / 'calibration' / 'cam0_intrinsics.json'}: not a readable video" in line and "/../" not in line, line


def test_track_with_nan_in_the_imu_is_one_line_naming_the_sample(quick_session, tmp_path):
    """NaN in 10 gyro values said "the IMU and the poses do not overlap"; NaN in
    2 accelerometer cts changed the trajectory silently."""
    import json

    s = _copy_session(quick_session, tmp_path / "s")
    d = json.loads((quick_session / "onboard" / "imu_data.json").read_text())
    y = (s / "session.yaml").read_text()
    (s / "session.yaml").write_text(y.replace("path: onboard/imu_data.json", "path: imu_nan.json"))
    for stream, k0, edit in (("GYRO", 100, lambda x: x["value"].__setitem__(1, float("nan"))),
                             ("ACCL", 40, lambda x: x.__setitem__("cts", float("nan")))):
        bad = json.loads(json.dumps(d))
        samples = bad["1"]["streams"][stream]["samples"]
        for k in range(k0, k0 + (10 if stream == "GYRO" else 2)):
            edit(samples[k])
        (s / "imu_nan.json").write_text(json.dumps(bad))  # json writes NaN, as a buggy exporter would
        line = _one_line(CliRunner().invoke(app, ["track", str(s), "--quiet"]))
        what = "value[1]" if stream == "GYRO" else "cts"
        assert f"{s / 'imu_nan.json'}: {'gyro' if stream == 'GYRO' else 'accel'}" in line and f"sample {k0}: {what} is NaN, expected a finite number" in line, line


def test_broken_files_met_through_the_cli_are_one_line(quick_session, tmp_path):
    """The readers' fixes where a user meets them: a ragged rig.json in
    localize, a 0xFF byte in marker_poses.csv in track, a 400-digit fx in check,
    a repeated IMU time in track (named by its place in the file)."""
    import json

    s = _copy_session(quick_session, tmp_path / "s")
    # no records: files from an older agrumi, or edited by hand (with records a
    # changed rig.json is first of all stale: tests/test_run.py)
    shutil.rmtree(s / "output" / "records")
    rig = s / "output" / "rig.json"
    good_rig = rig.read_text()
    d = json.loads(good_rig)
    d["cameras"]["cam1"]["T_world_cam"][1] = [0.0, 1.0, 0.0]
    rig.write_text(json.dumps(d))
    line = _one_line(CliRunner().invoke(app, ["localize", str(s), "--quiet"]))
    assert f"{rig}: " in line and "cameras.cam1.T_world_cam" in line, line
    rig.write_text(good_rig)

    mp = s / "output" / "marker_poses.csv"
    data = bytearray(mp.read_bytes())
    data[data.index(b"\n", data.index(b"\n") + 1) + 3] = 0xFF  # a byte of line 3
    mp.write_bytes(bytes(data))
    line = _one_line(CliRunner().invoke(app, ["track", str(s), "--quiet"]))
    assert f"{mp}: line 3: " in line and "0xff" in line, line
    shutil.copy(quick_session.parent / "pristine-output" / "marker_poses.csv", mp)

    cam = json.loads((quick_session / "calibration" / "cam0_intrinsics.json").read_text())
    (s / "cam0_huge.json").write_text(json.dumps(cam).replace(f'"fx": {cam["fx"]}', '"fx": 1' + "0" * 400))
    y = (s / "session.yaml").read_text()
    (s / "session.yaml").write_text(y.replace("intrinsics: calibration/cam0_intrinsics.json", "intrinsics: cam0_huge.json"))
    r = CliRunner().invoke(app, ["check", str(s), "--quiet"])
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert any(f"{s / 'cam0_huge.json'}: field 'fx'" in ln for ln in r.output.splitlines()), r.output
    (s / "session.yaml").write_text(y)

    imu = json.loads((quick_session / "onboard" / "imu_data.json").read_text())
    g = imu["1"]["streams"]["GYRO"]["samples"]
    g[25]["cts"] = g[20]["cts"]
    (s / "imu_repeat.json").write_text(json.dumps(imu))
    (s / "session.yaml").write_text(y.replace("path: onboard/imu_data.json", "path: imu_repeat.json"))
    line = _one_line(CliRunner().invoke(app, ["track", str(s), "--quiet"]))
    assert f"{s / 'imu_repeat.json'}: gyro sample 25" in line and "sample 20" in line, line
