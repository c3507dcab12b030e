"""agrumi segment on simulated sessions, against groundtruth/events.json."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml
from builders import copy_session

from agrumi.errors import InputError
from agrumi.io import read_csv, read_json, read_tag_detection_pkl, read_tum
from agrumi.segment import run_segment, umi_gripper_width


def check_against_truth(root, result, max_frames=2):
    gt = read_json(root / "groundtruth/events.json")["tasks"]
    found = result.tasks
    assert len(found) == len(gt), ([(t.start_frame, t.end_frame) for t in found], [(t["start_frame"], t["end_frame"]) for t in gt])
    for f, t in zip(found, gt):
        assert f.complete
        assert abs(f.start_frame - t["start_frame"]) <= max_frames, (f, t)
        assert abs(f.end_frame - t["end_frame"]) <= max_frames, (f, t)
    sig = read_csv(root / "output/signals.csv", ["t", "width_m", "storage_distance_m"])
    w_true = read_csv(root / "groundtruth/gripper_width.csv", ["t", "width_m"])["width_m"]
    ok = np.isfinite(sig["width_m"])
    width_err = np.median(np.abs(sig["width_m"][ok] - w_true[ok]))
    _, xyz, _ = read_tum(root / "groundtruth/trajectory.tum")
    st = np.asarray(read_json(root / "groundtruth/imu.json")["T_world_storage"])[:3, 3]
    d_true = np.linalg.norm(xyz - st, axis=1)
    okd = np.isfinite(sig["storage_distance_m"])
    dist_err = np.median(np.abs(sig["storage_distance_m"][okd] - d_true[okd]))
    return width_err, dist_err


def test_segments_match_ground_truth(quick_session, pristine_output, tmp_path):
    """Every task found, none spurious, boundaries within 2 frames; width within
    2 mm and storage distance within 1 cm (medians)."""
    quick_session = copy_session(quick_session, pristine_output, tmp_path / "s")  # the shared one is read-only
    r = run_segment(quick_session)
    width_err, dist_err = check_against_truth(quick_session, r)
    assert width_err < 0.002 and dist_err < 0.01, (width_err, dist_err)
    assert r.calibration.source == "calibration clip"
    seg = json.loads((quick_session / "output/segments.json").read_text())
    assert [t["start_frame"] for t in seg["tasks"]] == [t.start_frame for t in r.tasks]
    q = seg["tasks"][0]["quality"]
    assert q["left_finger_detection_rate"] > 0.95 and q["left_finger_longest_gap_s"] < 0.2
    assert (quick_session / "output/segments.png").stat().st_size > 10_000


def test_segments_with_20_percent_finger_dropouts(dropout_session, tmp_path):
    """The same accuracy when finger markers are missing in 20 % of frames."""
    dropout_session = copy_session(dropout_session, None, tmp_path / "s")  # the shared one is read-only
    r = run_segment(dropout_session)
    assert 0.7 < r.detection_rates["left_finger"] < 0.9
    width_err, dist_err = check_against_truth(dropout_session, r)
    assert width_err < 0.002 and dist_err < 0.01


def storage_in_view(root) -> np.ndarray:
    """Frames where the storage marker is near (< 60 cm), central (< 35 deg off
    axis) and facing the camera (< 60 deg): where a clear view finds it."""
    from agrumi.geometry import invert, transform_from_pose

    _, xyz, q = read_tum(root / "groundtruth/trajectory.tum")
    T_W_st = np.asarray(read_json(root / "groundtruth/imu.json")["T_world_storage"])
    out = []
    for p, qq in zip(xyz, q):
        T = invert(transform_from_pose(p, qq)) @ T_W_st
        v = T[:3, 3]
        d = np.linalg.norm(v)
        out.append(d < 0.6 and np.degrees(np.arccos(v[2] / d)) < 35 and np.degrees(np.arccos(-T[:3, 2] @ v / d)) < 60)
    return np.array(out)


def test_segments_with_the_storage_marker_partly_occluded(occluded_session, tmp_path):
    """The same accuracy when a leaf hides the storage marker part of the time."""
    occluded_session = copy_session(occluded_session, None, tmp_path / "s")  # the shared one is read-only
    r = run_segment(occluded_session)
    seen = read_csv(occluded_session / "output/signals.csv", ["storage"])["storage"] > 0
    in_view = storage_in_view(occluded_session)
    assert seen[in_view].mean() < 0.8  # the leaf really hides it
    width_err, dist_err = check_against_truth(occluded_session, r)
    assert width_err < 0.002 and dist_err < 0.01


def test_demo_calibration_without_a_clip(quick_session, tmp_path):
    """Without a gripper-calibration clip the width is calibrated from the demo
    itself (its open state), still within 2 mm of the truth."""
    root = tmp_path / "s"
    shutil.copytree(quick_session, root)
    cfg = yaml.safe_load((root / "session.yaml").read_text())
    del cfg["onboard"]["gripper_calibration"]
    (root / "session.yaml").write_text(yaml.safe_dump(cfg))
    r = run_segment(root)
    assert r.calibration.source == "demo"
    width_err, _ = check_against_truth(root, r)
    assert width_err < 0.002


def test_width_matches_umis_formula_on_the_same_detections(quick_session):
    """tag_detection.pkl is UMI's layout, and UMI's get_gripper_width on it gives
    our raw width."""
    frames = read_tag_detection_pkl(quick_session / "output/tag_detection.pkl")
    sig = read_csv(quick_session / "output/signals.csv", ["width_raw_m"])
    assert set(frames[0]) == {"frame_idx", "time", "tag_dict"}
    assert set(next(iter(frames[0]["tag_dict"].values()))) == {"rvec", "tvec", "corners"}
    w = np.array([umi_gripper_width(f["tag_dict"], 0, 1) or np.nan for f in frames])
    np.testing.assert_allclose(w, sig["width_raw_m"], atol=1e-9, equal_nan=True)


def test_no_finger_markers_is_a_clear_error(quick_session, tmp_path):
    """A session whose video shows no finger markers names the ids, the dictionary
    and how much of the video was checked."""
    root = tmp_path / "s"
    shutil.copytree(quick_session, root)
    cfg = yaml.safe_load((root / "session.yaml").read_text())
    cfg["gripper"]["left_finger"]["id"], cfg["gripper"]["right_finger"]["id"] = 40, 41
    (root / "session.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(InputError, match=r"no finger marker \(ids 40 and 41, DICT_4X4_50\) found in any of the \d+ frames"):
        run_segment(root)


def test_tracking_detector_keeps_the_full_search_detections(quick_session):
    """The fast path (windows, coarse-to-fine, two threads) keeps >= 99 % of the
    finger detections of a full-resolution search of every frame, corners within 0.5 px."""
    from agrumi.config import load_session
    from agrumi.segment import detect_video

    s = load_session(quick_session)
    ids = {0: 0.016, 1: 0.016, 12: 0.16}
    fast = detect_video(s, s.path(s.config.onboard.video), ids, "x", lambda *a: None, fast=True, workers=2)
    full = detect_video(s, s.path(s.config.onboard.video), ids, "x", lambda *a: None, fast=False, workers=1)
    base = [(f, b[k], k) for f, b in zip(fast.tag_dicts, full.tag_dicts) for k in (0, 1) if k in b]
    kept = [k in f for f, _, k in base]
    assert len(base) > 1000 and np.mean(kept) >= 0.99
    diff = np.array([np.abs(f[k]["corners"] - b["corners"]).max() for f, b, k in base if k in f])
    # at this small resolution a handful of frames settle on another sub-pixel corner
    assert np.mean(diff > 0.5) < 0.005 and np.percentile(diff, 99) < 0.05, (diff.max(), np.mean(diff > 0.5))


def test_outputs_do_not_depend_on_the_number_of_workers(quick_session, tmp_path, monkeypatch):
    """segment with 1 worker (one decoding range) and with 2 (the video cut at
    a keyframe) writes the same files, byte for byte: the trackers restart at
    every keyframe and the range before measures the rotation into the next
    range's first frame, so no range's first frame is left without one."""
    from agrumi.video import VideoReader

    with VideoReader(quick_session / "onboard/video.mp4") as r:
        assert len(r.index().chunks(2)) == 2  # two ranges really
    outs = {}
    for workers in (1, 2):
        root = tmp_path / f"w{workers}"
        shutil.copytree(quick_session, root, ignore=shutil.ignore_patterns("output"))
        monkeypatch.setenv("AGRUMI_WORKERS", str(workers))
        run_segment(root)
        outs[workers] = root / "output"
    for name in ("segments.json", "signals.csv", "onboard_rotation.csv", "segments.png"):
        assert (outs[1] / name).read_bytes() == (outs[2] / name).read_bytes(), name
    # the pickle's bytes depend on which objects are shared (its memo), so its values
    a, b = (read_tag_detection_pkl(o / "tag_detection.pkl") for o in (outs[1], outs[2]))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x["frame_idx"] == y["frame_idx"] and x["time"] == y["time"] and x["tag_dict"].keys() == y["tag_dict"].keys()
        for k, tag in x["tag_dict"].items():
            assert tag.keys() == y["tag_dict"][k].keys()
            assert all(np.array_equal(v, y["tag_dict"][k][f]) for f, v in tag.items()), (x["frame_idx"], k)
    rot = read_csv(outs[2] / "onboard_rotation.csv", ["rx"])["rx"]
    assert np.flatnonzero(np.isnan(rot)).tolist() == [0]  # the video's first frame only


def test_cli_segment_with_clips_and_suggestions(quick_session, pristine_output, tmp_path):
    """`agrumi segment --clips --suggest` writes one clip per task and explains
    each suggested threshold."""
    from typer.testing import CliRunner

    from agrumi.cli import app

    quick_session = copy_session(quick_session, pristine_output, tmp_path / "s")

    res = CliRunner().invoke(app, ["segment", str(quick_session), "--clips", "--suggest"])
    assert res.exit_code == 0, res.output
    assert "max_fruit_size_m =" in res.output and "storage_leave_distance_m =" in res.output
    clips = sorted((quick_session / "output/clips").glob("task_*.mp4"))
    assert len(clips) == 2
    from agrumi.video import VideoReader

    seg = json.loads((quick_session / "output/segments.json").read_text())["tasks"]
    with VideoReader(clips[0]) as r:
        assert sum(1 for _ in r.frames(gray=True)) == seg[0]["end_frame"] - seg[0]["start_frame"] + 1


def test_unreadable_video_is_a_clear_error(quick_session, tmp_path):
    """A video file that is not a video stops with one line naming it."""
    from typer.testing import CliRunner

    from agrumi.cli import app

    root = tmp_path / "s"
    shutil.copytree(quick_session, root)
    (root / "onboard/video.mp4").write_bytes(b"not a video at all")
    res = CliRunner().invoke(app, ["segment", str(root), "--quiet"])
    assert res.exit_code == 1
    assert "video.mp4" in res.output and "not a readable video" in res.output and "Traceback" not in res.output


def test_width_matches_umis_own_pose_on_the_same_corners(quick_session):
    """UMI's pipeline (fisheye undistortPoints, then PnP, then get_gripper_width) on
    our detected corners gives our width to within a fraction of a millimetre:
    the finger markers sit well inside 90 deg, where both pose methods are right;
    they weigh the corner noise differently (IPPE on different planes)."""
    import cv2

    from agrumi.config import load_session
    from agrumi.markers import aruco_object_corners

    s = load_session(quick_session)
    cam = s.onboard_camera(480, 360)
    frames = read_tag_detection_pkl(quick_session / "output/tag_detection.pkl")
    ours, umi = [], []
    for f in frames[::5]:
        td = f["tag_dict"]
        umi_td = {}
        for mid in (0, 1):
            if mid in td:
                und = cv2.fisheye.undistortPoints(td[mid]["corners"].reshape(-1, 1, 2), cam.K, cam.D, P=cam.K)
                _, rvec, tvec = cv2.solvePnP(aruco_object_corners(0.016), und, cam.K, np.zeros(5), flags=cv2.SOLVEPNP_IPPE_SQUARE)
                umi_td[mid] = {"tvec": tvec.ravel()}
        a, b = umi_gripper_width(td, 0, 1), umi_gripper_width(umi_td, 0, 1)
        if a is not None and b is not None:
            ours.append(a)
            umi.append(b)
    assert len(ours) > 150
    diff = np.abs(np.array(ours) - np.array(umi))
    assert np.median(diff) < 5e-4 and diff.max() < 1e-3, (np.median(diff), diff.max())
