"""agrumi view: the Rerun recording of a session, read back with Rerun's own reader."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

rr = pytest.importorskip("rerun")

import builders  # noqa: E402
from agrumi import io  # noqa: E402
from agrumi.errors import InputError  # noqa: E402
from agrumi.video import VideoReader  # noqa: E402
from agrumi.view import (  # noqa: E402
    _Writer,
    check_recording,
    gap_spans,
    phase_per_frame,
    read_recording,
    recorded,
    write_recording,
)

#: every 4th frame keeps the recording's cost in the suite low; the streams' counts follow it
EVERY = 4


@pytest.fixture(scope="module")
def recording(quick_session, tmp_path_factory):
    """The quick session's recording (written beside it, the session untouched) and its contents."""
    path = tmp_path_factory.mktemp("view") / "quick.rrd"
    res = write_recording(quick_session, path, every=EVERY, max_res=320)
    return res, read_recording(path)


def test_entity_paths(recording):
    """Every stream of a fully processed session is in the recording."""
    _, rec = recording
    want = {"world", "world/rig", "onboard/image", "onboard/image/markers", "signals/width_m", "signals/storage_distance_m",
            "signals/phase", "signals/thresholds/max_fruit_size_m", "signals/thresholds/storage_leave_distance_m",
            "signals/pos_std_m", "tasks", "tasks/phase", "tasks/marker_gaps",
            "world/rig/trajectory/camera", "world/rig/trajectory/camera_path", "world/rig/trajectory/tcp",
            "world/rig/trajectory/uncertainty", "world/rig/groundtruth/camera",
            "world/rig/marker_poses/cam0", "world/rig/marker_poses/cam1", "world/rig/tags/tag0", "world/rig/tags/tag1"}
    for cam in ("cam0", "cam1"):
        want |= {f"world/rig/cameras/{cam}", f"world/rig/cameras/{cam}/image", f"world/rig/cameras/{cam}/image/body_markers",
                 f"world/rig/cameras/{cam}/image/tags"}
    assert want <= set(rec), sorted(want - set(rec))


def test_frames_per_stream(recording, quick_session):
    """Each video logs ceil(frames / every) images, on its own frame timeline and the session clock."""
    _, rec = recording
    with VideoReader(quick_session / "onboard/video.mp4") as r:
        n, fps = r.n_frames, r.fps
    frames, _ = recorded(rec, "onboard/image", "EncodedImage:media_type", "onboard_frame")
    assert len(frames) == math.ceil(n / EVERY) == 204
    np.testing.assert_array_equal(frames, np.arange(0, n, EVERY))
    t, _ = recorded(rec, "onboard/image", "EncodedImage:media_type")
    np.testing.assert_allclose(t, np.arange(0, n, EVERY) / fps, atol=1e-9)
    assert len(recorded(rec, "onboard/image/markers", "Boxes2D:half_sizes", "onboard_frame")[0]) == 204
    for cam, n_cam in (("cam0", 427), ("cam1", 523)):
        f, _ = recorded(rec, f"world/rig/cameras/{cam}/image", "EncodedImage:media_type", f"{cam}_frame")
        assert len(f) == math.ceil(n_cam / EVERY)
        assert len(recorded(rec, f"world/rig/cameras/{cam}/image/tags", "Boxes2D:half_sizes", f"{cam}_frame")[0]) == len(f)
    # both cameras see their tags in most logged frames: the detections are drawn
    _, tags = recorded(rec, "world/rig/cameras/cam0/image/tags", "Boxes2D:half_sizes", "cam0_frame")
    assert np.mean([len(b) > 0 for b in tags]) > 0.5


def test_trajectory_equals_tum(recording, quick_session):
    """The logged fused trajectory is trajectory.tum to 1e-9, one pose per on-board frame."""
    _, rec = recording
    t, xyz, q = io.read_tum(quick_session / "output/trajectory.tum")
    ent = "world/rig/trajectory/camera"
    got = np.c_[tuple(np.ravel(recorded(rec, ent, f"tum_{c}")[1]) for c in ("x", "y", "z", "qx", "qy", "qz", "qw"))]
    t_got, _ = recorded(rec, ent, "tum_x")
    assert len(t_got) == len(t) == 816
    np.testing.assert_allclose(t_got, t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(got, np.c_[xyz, q], atol=1e-9, rtol=0)
    # the transform the viewer draws is the same pose in float32
    _, tr = recorded(rec, ent, "Transform3D:translation")
    np.testing.assert_allclose(np.asarray(tr, float).reshape(-1, 3), xyz, atol=1e-6)


def test_task_spans_match_segments(recording, quick_session):
    """One labelled span per task of segments.json, from its start to the next, with its verdict."""
    _, rec = recording
    tasks = io.read_segments(quick_session / "output/segments.json")["tasks"]
    verdicts = {v["index"]: v["verdict"] for v in io.read_json(quick_session / "output/verdicts.json")["tasks"]}
    t, labels = recorded(rec, "tasks", "StateChange:state")
    np.testing.assert_allclose(t, [x["start_time"] for x in tasks] + [tasks[-1]["end_time"]], atol=1e-9)
    assert [lab[0] for lab in labels[:-1]] == [f"task {x['index']}: {verdicts[x['index']]}" for x in tasks]
    assert labels[-1] == [""]  # the last task ends
    t_ph, phases = recorded(rec, "tasks/phase", "StateChange:state")
    assert [p[0] for p in phases[:3]] == ["approach", "holding", "leaving"]
    np.testing.assert_allclose(t_ph[:3], [tasks[0]["start_time"], tasks[0]["grasp_time"], tasks[0]["release_time"]], atol=1e-9)


def test_checker_agrees_with_the_session(recording, quick_session):
    """check_recording finds nothing wrong with a recording of the session."""
    res, rec = recording
    assert check_recording(rec, quick_session, every=EVERY) == []
    assert res.notes == []  # every stage's outputs were there


def test_checker_catches_a_missing_or_shifted_stream(recording, quick_session):
    """A stream left out, or one moved by a frame on the session clock, is reported."""
    _, rec = recording
    missing = {k: v for k, v in rec.items() if k != "world/rig/cameras/cam1/image"}
    assert check_recording(missing, quick_session, every=EVERY) == ["world/rig/cameras/cam1/image: missing"]
    for entity in ("world/rig/trajectory/camera", "tasks", "onboard/image", "world/rig/marker_poses/cam0"):
        shifted = copy.deepcopy(rec)
        for chunk in shifted[entity]:
            if "session_time" in chunk:
                chunk["session_time"] = [t + 1 / 60 for t in chunk["session_time"]]
        problems = check_recording(shifted, quick_session, every=EVERY)
        assert problems and all(p.startswith(entity) for p in problems), (entity, problems)
    fewer = copy.deepcopy(rec)
    for chunk in fewer["onboard/image"]:
        for k in chunk:
            chunk[k] = chunk[k][1:] if chunk[k] and k != "_rows" else chunk[k]
    assert any("onboard/image" in p for p in check_recording(fewer, quick_session, every=EVERY))


def test_partial_session_shows_what_exists(quick_session, pristine_output, tmp_path):
    """Before track, the recording holds the videos, signals, tasks and rig, and says what is missing."""
    s = builders.copy_session(quick_session, pristine_output, tmp_path / "s", drop=("track", "evaluate"))
    res = write_recording(s, every=32, max_res=96)
    assert res.path == s / "output/session.rrd"
    rec = read_recording(res.path)
    assert {"onboard/image", "signals/width_m", "tasks", "world/rig/cameras/cam0/image", "world/rig/tags/tag1"} <= set(rec)
    assert not any(k.startswith("world/rig/trajectory") or k.startswith("world/rig/marker_poses") for k in rec)
    assert any("trajectory.tum not found" in n for n in res.notes)
    assert any(n.startswith("cam1: no clock offset") for n in res.notes)
    # without clock offsets the external frames are on their own timelines only
    assert len(recorded(rec, "world/rig/cameras/cam1/image", "EncodedImage:media_type")[0]) == 0
    assert len(recorded(rec, "world/rig/cameras/cam1/image", "EncodedImage:media_type", "cam1_frame")[0]) == math.ceil(523 / 32)
    assert check_recording(rec, s, every=32) == []


def test_no_partial_file(quick_session, tmp_path, monkeypatch):
    """A recording that fails part-way leaves no .rrd and no temporary file."""
    def fail(self):
        raise InputError("stop")

    monkeypatch.setattr(_Writer, "run", fail)
    with pytest.raises(InputError):
        write_recording(quick_session, tmp_path / "x.rrd")
    assert list(tmp_path.iterdir()) == []


def test_without_rerun_one_line_error(quick_session, tmp_path, monkeypatch):
    """Without the Rerun SDK the error says how to install it."""
    import sys

    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(InputError, match=r"pip install 'agrumi\[view\]'"):
        write_recording(quick_session, tmp_path / "x.rrd")


def test_math():
    """The levelling rotation takes -g to +z; gaps and phases follow their inputs."""
    from agrumi.geometry import level_rotation

    g = np.array([1.0, -9.0, 3.0])
    R = level_rotation(g)
    np.testing.assert_allclose(R @ (-g / np.linalg.norm(g)), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    t = np.arange(10) / 10
    assert gap_spans(t, np.array([0, 0, 0.3, 0.4, 0, 0, 0, 0, 0.5, 0.6])) == [(0.2, 0.4), (0.8, 0.9)]
    ph = phase_per_frame(8, [{"start_frame": 1, "end_frame": 7, "grasp_frame": 3, "release_frame": 5}])
    np.testing.assert_array_equal(ph, [np.nan, 0, 0, 1, 1, 2, 2, np.nan])


def test_cli_and_spawn_without_display(quick_session, tmp_path, monkeypatch):
    """agrumi view passes its options on; --spawn without a display says where to open the file."""
    from typer.testing import CliRunner

    from agrumi.cli import app

    seen = {}
    monkeypatch.setattr(_Writer, "run", lambda self: seen.update(every=self.every, max_res=self.max_res))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "x.rrd"
    res = CliRunner().invoke(app, ["view", str(quick_session), "--save", str(out), "--every", "3", "--max-res", "0", "--spawn"])
    assert res.exit_code == 0, res.output
    assert seen == {"every": 3, "max_res": None} and out.is_file()
    assert "no display here" in res.output and f"Wrote {out}" in " ".join(res.output.split())
    res = CliRunner().invoke(app, ["view", str(quick_session), "--every", "0"])
    assert res.exit_code == 1 and len(res.output.strip().splitlines()) == 1


def test_orbslam3_is_aligned_onto_the_trajectory(quick_session, pristine_output, tmp_path):
    """A monocular ORB-SLAM3 trajectory, in its own world and scale, is drawn where the fused one is."""
    from scipy.spatial.transform import Rotation

    s = builders.copy_session(quick_session, pristine_output, tmp_path / "s")
    t, xyz, q = io.read_tum(s / "output/trajectory.tum")
    R = Rotation.from_rotvec([0.3, -1.0, 0.5])
    lost = np.zeros(len(t), bool)
    lost[:20] = True  # not initialised yet, as ORB-SLAM3 starts
    (s / "output/slam-mono").mkdir()
    io.write_umi_camera_trajectory(s / "output/slam-mono/camera_trajectory.csv", t, 0.4 * R.apply(xyz) + [1.0, 2.0, -3.0],
                                   (R * Rotation.from_quat(q)).as_quat(), lost)
    res = write_recording(s, every=64, max_res=64)
    t_got, p = recorded(read_recording(res.path), "world/rig/orbslam3/mono", "Transform3D:translation")
    np.testing.assert_allclose(t_got, t[20:], atol=1e-6)  # the CSV's 6 decimals
    np.testing.assert_allclose(np.asarray(p, float).reshape(-1, 3), xyz[20:], atol=1e-4)
