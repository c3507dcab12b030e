"""File formats: round trips, one-line errors naming file and line, atomic writes."""

import datetime as dt

import numpy as np
import pytest

from agrumi.errors import FormatError
from agrumi.io import (
    atomic_path,
    read_imu_json,
    read_tum,
    write_imu_json,
    write_tum,
)
from agrumi.imu import ImuData, ImuStream


def test_tum_round_trip(tmp_path):
    """What write_tum writes, read_tum reads back to 1e-9."""
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 10, 50))
    xyz = rng.normal(size=(50, 3))
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    write_tum(tmp_path / "a.tum", t, xyz, q, header="test")
    t2, xyz2, q2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(np.column_stack([t2, xyz2, q2]), np.column_stack([t, xyz, q]), atol=1e-9)


def test_malformed_tum_names_the_line(tmp_path):
    """A short row is reported with its file and line number."""
    (tmp_path / "b.tum").write_text("# header\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    with pytest.raises(FormatError, match=r"b.tum: line 3: expected 8 values"):
        read_tum(tmp_path / "b.tum")


def test_imu_json_round_trip_in_umi_layout(tmp_path):
    """imu_data.json has UMI's gopro-telemetry layout and reads back on the same clock."""
    t = np.arange(100) / 200.0 + 0.003
    v = np.random.default_rng(1).normal(size=(100, 3))
    write_imu_json(tmp_path / "imu.json", ImuData(ImuStream(t, v), ImuStream(t, 2 * v)), 60.0, dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc))
    import json

    raw = json.loads((tmp_path / "imu.json").read_text())
    s0 = raw["1"]["streams"]["ACCL"]["samples"][0]
    assert set(s0) == {"value", "cts", "date"} and s0["cts"] == pytest.approx(3.0) and s0["date"].endswith("Z")
    assert raw["frames/second"] == 60.0
    back = read_imu_json(tmp_path / "imu.json")
    np.testing.assert_allclose(back.accel.t_s, t, atol=1e-9)
    np.testing.assert_allclose(back.gyro.values, 2 * v, atol=1e-8)


def test_imu_json_without_gyro_names_the_field(tmp_path):
    (tmp_path / "imu.json").write_text('{"1": {"streams": {"ACCL": {"samples": [{"value": [0, 0, 9.8], "cts": 0}]}}}}')
    with pytest.raises(FormatError, match=r"imu.json: field '1.streams.GYRO.samples' is missing"):
        read_imu_json(tmp_path / "imu.json")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    """A writer that fails midway leaves neither a partial file nor a changed target."""
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_atomic_write_gives_an_ordinary_file_mode(tmp_path):
    """The temporary file is private (mkstemp's 0600); the output is not: it gets
    0666 less the umask, as any new file, so others on a shared disk can read it."""
    import os

    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "out.txt") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "out.txt").stat().st_mode & 0o777 == 0o644


# -- broken files (issue 16): one FormatError line naming the file and the field ------------
import json  # noqa: E402

from agrumi import io  # noqa: E402


def one_line_error(read, path, *words) -> str:
    """The FormatError of ``read(path)``: one line naming the file and every one of ``words``."""
    with pytest.raises(FormatError) as e:
        read(path)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def _edit_json(path, edit) -> None:
    obj = json.loads(path.read_text())
    edit(obj)
    path.write_text(json.dumps(obj))


def test_rig_json_with_a_ragged_or_huge_row_names_the_camera(tmp_path):
    """A ragged T_world_cam row was numpy's 'inhomogeneous shape' ValueError; a
    400-digit entry an OverflowError, an inf translation passed."""
    p = tmp_path / "rig.json"
    io.write_rig_json(p, {"cam0": (np.eye(4), 0.0, {}), "cam1": (np.eye(4), None, {})}, covariances={"cam0": np.eye(6), "cam1": None})
    good = p.read_text()
    _edit_json(p, lambda o: o["cameras"]["cam1"]["T_world_cam"].__setitem__(1, [0, 1, 0]))
    one_line_error(io.read_rig_json, p, "cameras.cam1.T_world_cam", "4x4")
    one_line_error(io.read_rig_covariances, p, "cameras.cam1.T_world_cam")
    for bad in ("1" + "0" * 400, "1e400"):
        p.write_text(good.replace('"T_world_cam": [\n        [\n          1.0', '"T_world_cam": [\n        [\n          ' + bad, 1))
        one_line_error(io.read_rig_json, p, "cameras.cam0.T_world_cam")
    p.write_text(good)
    _edit_json(p, lambda o: o["cameras"]["cam0"].__setitem__("cov_6x6", [[1] * 6] * 5 + [[1] * 5]))
    one_line_error(io.read_rig_covariances, p, "cameras.cam0.cov_6x6")
    p.write_text(good)
    _edit_json(p, lambda o: o["cameras"]["cam0"].__setitem__("clock_offset", float("nan")))
    one_line_error(io.read_rig_json, p, "cameras.cam0.clock_offset is NaN")


def _marker_poses(path):
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 1.0]
    io.write_marker_poses(path, {"cam0": [{"frame": 0, "t": 0.0, "T": None},
                                          {"frame": 1, "t": 0.03, "T": T, "n_markers": 2, "rms_px": 0.5, "ambiguous": False,
                                           "cov": np.eye(6)}]})


def test_marker_poses_with_a_0xff_byte_names_the_line(tmp_path):
    """One 0xFF byte was a UnicodeDecodeError from _csv_rows' text-mode open()."""
    p = tmp_path / "marker_poses.csv"
    _marker_poses(p)
    assert io.read_marker_poses(p)["cam0"]["n_markers"].tolist() == [0, 2]
    lines = p.read_bytes().split(b"\n")
    lines[2] = lines[2][:5] + b"\xff" + lines[2][6:]
    p.write_bytes(b"\n".join(lines))
    one_line_error(io.read_marker_poses, p, "line 3", "0xff")


def test_marker_poses_checks_what_its_readers_rely_on(tmp_path):
    """A fractional frame, a zero quaternion or an ambiguity flag of 2 name the line and field."""
    p = tmp_path / "marker_poses.csv"
    _marker_poses(p)
    good = p.read_text().splitlines()
    col = io.MARKER_POSE_COLUMNS.index
    for name, value, words in (("frame", "1.5", "field 'frame' is 1.5"), ("qw", "0", "quaternion"), ("ambiguous", "2", "'ambiguous'"),
                               ("t", "nan", "field 't' is NaN"), ("qx", "nan", "field 'qx' is NaN")):
        cells = good[2].split(",")
        cells[col(name)] = value
        p.write_text("\n".join(good[:2] + [",".join(cells)]) + "\n")
        one_line_error(io.read_marker_poses, p, "line 3", words)


def test_intrinsics_with_a_400_digit_or_nan_number_name_the_field(tmp_path):
    """A 400-digit fx was an OverflowError (agrumi check and load_session read it too)."""
    from agrumi.camera import UMI_GOPRO_2_7K, PinholeCamera

    p = tmp_path / "cam0.json"
    io.write_pinhole_intrinsics(p, PinholeCamera(1280, 720, 700.5, 700.0, 640.0, 360.0))
    good = p.read_text()
    p.write_text(good.replace('"fx": 700.5', '"fx": 1' + "0" * 400))
    one_line_error(io.read_pinhole_intrinsics, p, "field 'fx'", "expected a positive finite number")
    p.write_text(good.replace('"fx": 700.5', '"fx": NaN'))
    one_line_error(io.read_pinhole_intrinsics, p, "field 'fx' is NaN")
    p.write_text(good)
    _edit_json(p, lambda o: o["distortion"].__setitem__(2, 10 ** 400))
    one_line_error(io.read_pinhole_intrinsics, p, "field 'distortion' [2]")
    p.write_text(good.replace('"image_width": 1280', '"image_width": -1280'))
    one_line_error(io.read_pinhole_intrinsics, p, "field 'image_width' is -1280, expected a positive integer")
    q = tmp_path / "gopro.json"
    io.write_openicc_intrinsics(q, UMI_GOPRO_2_7K, 59.94)
    _edit_json(q, lambda o: o["intrinsics"].__setitem__("focal_length", float("inf")))
    one_line_error(io.read_openicc_intrinsics, q, "field 'focal_length' is inf")


def _bad_pose_files(tmp_path, fmt, q_bad):
    """A valid trajectory file of ``fmt`` whose third pose has the quaternion
    ``q_bad``, and the line that pose is on."""
    t = np.arange(5) * 0.1
    xyz = np.arange(15.0).reshape(5, 3)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (5, 1))
    q[2] = q_bad
    p = tmp_path / f"bad.{fmt}"
    if fmt == "tum":
        write_tum(p, t, xyz, q, header="one comment line")
        return p, 4
    if fmt == "umi":
        io.write_umi_camera_trajectory(p, t, xyz, q, np.array([False, True, False, False, False]))
        return p, 4
    if fmt == "euroc":
        rows = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
        rows += [f"{int(tt * 1e9)},{x},{y},{z},{qw},{qx},{qy},{qz}" for tt, (x, y, z), (qx, qy, qz, qw) in zip(t, xyz, q)]
        p.write_text("\n".join(rows) + "\n")
        return p, 4
    head = "Format Version,1.23,Export Frame Rate,100,Rotation Type,Quaternion,Length Units,Meters"
    rows = [head, "", ",Type," + ",".join(["Rigid Body"] * 7), ",Name," + ",".join(["gripper"] * 7), ",ID," + ",".join(["1"] * 7),
            ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position", "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z"]
    rows += [f"{k},{tt},{qx},{qy},{qz},{qw},{x},{y},{z}" if k != 1 else f"{k},{tt},,,,,,,"
             for k, (tt, (x, y, z), (qx, qy, qz, qw)) in enumerate(zip(t, xyz, q))]
    p.write_text("\n".join(rows) + "\n")
    return p, 10  # frame 1 is not tracked: the line is still the file's


@pytest.mark.parametrize("fmt", ["tum", "umi", "euroc", "motive"])
@pytest.mark.parametrize("q_bad", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [0, 0, 0, np.inf]])
def test_trajectory_with_a_zero_or_nan_quaternion_names_the_line(tmp_path, fmt, q_bad):
    """Every format of read_trajectory rejects a quaternion that is not unit, by its line
    (it reached SciPy's ValueError in agrumi ape)."""
    p, line = _bad_pose_files(tmp_path, fmt, q_bad)
    msg = one_line_error(lambda f: io.read_trajectory(f, fmt), p, f"line {line}: ")
    assert "quaternion" in msg or " q_" in msg, msg  # UMI's CSV names the field of a NaN


def test_trajectory_with_a_nan_time_or_position_names_the_line(tmp_path):
    p = tmp_path / "a.tum"
    p.write_text("# t x y z qx qy qz qw\n0 0 0 0 0 0 0 1\n0.1 0 nan 0 0 0 0 1\n")
    one_line_error(read_tum, p, "line 3: y is NaN, expected a finite number")
    p.write_text("0 0 0 0 0 0 0 1\ninf 0 0 0 0 0 0 1\n")
    one_line_error(read_tum, p, "line 2: t is inf")
    one_line_error(io.read_pose_file, p, "line 2: t is inf")
    p = tmp_path / "poses.csv"
    p.write_text("t,x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,0,1\n0.1,1" + "0" * 400 + ",0,0,0,0,0,1\n")
    one_line_error(io.read_pose_file, p, "line 3: field 'x' is inf")
    p = tmp_path / "gt.csv"
    p.write_text("1" + "0" * 30 + ",0,0,0,1,0,0,0\n")  # was an OverflowError converting to int64
    one_line_error(io.read_euroc_groundtruth, p, "line 1: timestamp")


def test_ape_with_a_zero_quaternion_is_one_line_naming_file_and_line(tmp_path):
    """agrumi ape on a TUM file with a zero quaternion: exit 1, one line on stderr."""
    from typer.testing import CliRunner

    from agrumi.cli import app

    t = np.arange(20) * 0.1
    xyz = np.column_stack([t, np.sin(t), np.cos(t)])
    q = np.tile([0.0, 0.0, 0.0, 1.0], (20, 1))
    write_tum(tmp_path / "ref.tum", t, xyz, q)
    q[6] = 0
    write_tum(tmp_path / "est.tum", t, xyz, q)
    r = CliRunner().invoke(app, ["ape", str(tmp_path / "ref.tum"), str(tmp_path / "est.tum"), "--quiet"])
    assert r.exit_code == 1, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{tmp_path / 'est.tum'}: line 7: quaternion" in lines[0], r.stderr
    assert "Traceback" not in r.output and r.stdout == ""


def _imu_json(path, n=30):
    t = np.arange(n) / 200.0
    v = np.random.default_rng(3).normal(size=(n, 3))
    write_imu_json(path, ImuData(ImuStream(t, v), ImuStream(t, v)), 60.0, dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc))
    return json.loads(path.read_text())


@pytest.mark.parametrize("stream, key, value, words", [
    ("ACCL", "cts", float("nan"), "accel sample 17: cts is NaN, expected a finite number"),
    ("GYRO", "cts", float("inf"), "gyro sample 17: cts is inf, expected a finite number"),
    ("GYRO", "value", [0.1, float("-inf"), 0.0], "gyro sample 17: value[1] is -inf, expected a finite number"),
    ("ACCL", "value", [0.1, 0.2, 10 ** 400], "accel sample 17: value[2] is 1000"),
    ("ACCL", "value", [0.1, "x", 0.3], "accel sample 17: value[1] is 'x', expected a finite number"),
    ("GYRO", "cts", True, "gyro sample 17: cts is True"),
])
def test_imu_json_with_a_non_finite_value_names_stream_field_and_sample(tmp_path, stream, key, value, words):
    p = tmp_path / "imu_data.json"
    obj = _imu_json(p)
    obj["1"]["streams"][stream]["samples"][17][key] = value
    p.write_text(json.dumps(obj))
    one_line_error(read_imu_json, p, words)


def test_imu_json_is_sorted_but_a_repeated_time_is_named_by_its_place_in_the_file(tmp_path):
    """Backward steps are sorted away, as ORB-SLAM3 sorts; a time given twice has no
    order: the error names both samples as the file numbers them, not as sorted."""
    p = tmp_path / "imu_data.json"
    obj = _imu_json(p)
    s = obj["1"]["streams"]["GYRO"]["samples"]
    s[20], s[5] = s[5], s[20]  # backwards
    p.write_text(json.dumps(obj))
    d = read_imu_json(p)
    assert np.all(np.diff(d.gyro.t_s) > 0)
    np.testing.assert_allclose(d.gyro.values[5], s[20]["value"], atol=1e-9)  # the sample of time 5 / 200 s
    s[25]["cts"] = s[20]["cts"]  # sample 25 repeats sample 20's time (which is 5 / 200 s, sorted 5th)
    p.write_text(json.dumps(obj))
    one_line_error(read_imu_json, p, "gyro sample 25:", "repeats sample 20's")


def test_imu_csv_with_a_non_finite_value_names_stream_field_and_sample(tmp_path):
    p = tmp_path / "imu.csv"
    rows = np.column_stack([np.arange(10) / 200.0, np.zeros((10, 3)), np.tile([0, 0, 9.8], (10, 1))])
    io.write_csv(p, io.IMU_CSV_COLUMNS, rows)
    good = p.read_text().splitlines()
    for j, value, words in ((1, "inf", "line 6: gyro sample 4: wx is inf"), (6, "nan", "line 6: accel sample 4: az is NaN"),
                            (0, "-inf", "line 6: gyro and accel sample 4: t is -inf")):
        cells = good[5].split(",")
        cells[j] = value
        p.write_text("\n".join(good[:5] + [",".join(cells)] + good[6:]) + "\n")
        one_line_error(io.read_imu_csv, p, words, "expected a finite number")


def test_tag_detection_pkl_broken_or_foreign_is_a_format_error(tmp_path):
    """Broken bytes (truncated, a directory, a list of ints) and a pickle that names
    any global but numpy's are FormatErrors; the last is refused, not run."""
    import pickle

    p = tmp_path / "tag_detection.pkl"
    tags = {3: {"rvec": np.zeros(3), "tvec": np.ones(3), "corners": np.zeros((4, 2))}}
    io.write_tag_detection_pkl(p, [{"frame_idx": 0, "time": 0.0, "tag_dict": tags}])
    assert io.read_tag_detection_pkl(p)[0]["tag_dict"][3]["tvec"].tolist() == [1, 1, 1]
    good = p.read_bytes()
    p.write_bytes(good[: len(good) // 2])
    one_line_error(io.read_tag_detection_pkl, p, "not a tag detection pickle")
    p.write_bytes(pickle.dumps([3]))
    one_line_error(io.read_tag_detection_pkl, p, "frame 0: expected a dict")
    p.write_bytes(pickle.dumps([{"frame_idx": 0, "time": 0.0, "tag_dict": {3: {"rvec": np.zeros(3), "tvec": np.ones(2), "corners": 0}}}]))
    one_line_error(io.read_tag_detection_pkl, p, "frame 0: tag 3: tvec must be 3 finite numbers")
    p.write_bytes(b"cbuiltins\nprint\n(S'ran'\ntR.")  # what pickle.load would run
    one_line_error(io.read_tag_detection_pkl, p, "global 'builtins.print' is not allowed")
    d = tmp_path / "dir.pkl"
    d.mkdir()
    one_line_error(io.read_tag_detection_pkl, d)


def test_text_readers_on_broken_text_are_format_errors(tmp_path):
    """Each was a Python exception: a 5000-digit integer (ValueError past Python's
    4300 digits), deep nesting (RecursionError), a YAML date 2026-13-01
    (ValueError), a CSV row shorter than its header (IndexError), Motive label
    rows shorter than the columns (IndexError)."""
    p = tmp_path / "a.json"
    p.write_text("[" + "1" * 5000 + "]")
    one_line_error(io.read_json, p, "not valid JSON")
    p.write_text("[" * 100000 + "]" * 100000)
    one_line_error(io.read_json, p, "not valid JSON")
    y = tmp_path / "a.yaml"
    y.write_text("when: 2026-13-01\n")
    one_line_error(io.read_yaml, y, "not valid YAML")
    y.write_text("a: \x01\n")
    one_line_error(io.read_yaml, y, "not valid YAML")
    c = tmp_path / "signals.csv"
    c.write_text("frame,t,width_m\n0,0.0\n")
    one_line_error(lambda f: io.read_csv(f, ["frame"]), c, "2 columns of numbers, expected 3")
    m = tmp_path / "take.csv"
    m.write_text("Format Version,1.23,Rotation Type,Quaternion\n,Type," + ",".join(["Rigid Body"] * 7) + "\n,Name,g,g\n"
                 ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position\nFrame,Time (Seconds),X,Y,Z,W,X,Y,Z\n0,0,0,0,0,1,0,0,0\n")
    one_line_error(io.read_motive_csv, m, "rigid body 'g' has no")


def _segments(path):
    tasks = [{"index": k, "start_time": a / 60, "end_time": b / 60, "start_frame": a, "end_frame": b, "grasp_time": None,
              "release_time": None, "grasp_frame": None, "release_frame": None, "complete": bool(k == 0), "end_inferred": False,
              "quality": {}} for k, (a, b) in enumerate(((0, 120), (120, 180)))]
    io.write_json(path, {"agrumi_version": "0", "video": "v.mp4", "fps": 60.0, "tasks": tasks, "thresholds": {}})


@pytest.mark.parametrize("edit, words", [
    (lambda o: o.pop("fps"), "field 'fps' is missing"),
    (lambda o: o.__setitem__("fps", 0), "field 'fps' is 0, expected a positive finite number"),
    (lambda o: o.__setitem__("tasks", {}), "field 'tasks' must be list"),
    (lambda o: o["tasks"][1].__setitem__("start_frame", "120"), "field 'tasks[1].start_frame' is '120', expected an integer"),
    (lambda o: o["tasks"][1].__setitem__("end_frame", 100), "field 'tasks[1].end_frame' is 100, expected at least start_frame 120"),
    (lambda o: o["tasks"][0].__setitem__("end_time", float("nan")), "field 'tasks[0].end_time' is NaN"),
    (lambda o: o["tasks"][0].pop("complete"), "field 'tasks[0].complete' is missing"),
    (lambda o: o["tasks"][0].__setitem__("complete", 1), "field 'tasks[0].complete' is 1, expected true or false"),
    (lambda o: o["tasks"][1].__setitem__("index", 0), "field 'tasks[1].index' is 0, the index of tasks[0] too"),
    (lambda o: o["tasks"][1].__setitem__("grasp_frame", -3), "field 'tasks[1].grasp_frame' is -3, expected a non-negative integer"),
    (lambda o: o["tasks"].append(7), "field 'tasks[2]' is 7, expected a mapping"),
])
def test_read_segments_names_the_task_and_field(tmp_path, edit, words):
    p = tmp_path / "segments.json"
    _segments(p)
    seg = io.read_segments(p)
    assert seg["fps"] == 60.0 and [t["complete"] for t in seg["tasks"]] == [True, False] and seg["tasks"][1]["start_frame"] == 120
    _edit_json(p, edit)
    one_line_error(io.read_segments, p, words)
