"""agrumi init and agrumi check: a session around a user's own videos, and every
missing or implausible value listed before any stage runs."""

from __future__ import annotations

import shutil

import pytest
from typer.testing import CliRunner

from agrumi.cli import app
from agrumi.errors import AgrumiError
from agrumi.io import read_yaml, write_yaml
from agrumi.realdata import run_check, run_init


def test_check_passes_a_complete_session(quick_session):
    r = run_check(quick_session)
    assert r.ok, r.problems
    assert any(x.startswith("onboard.video:") and "60.000 fps" in x for x in r.info)
    assert any("gyroscope" in x and "Hz" in x for x in r.info)
    assert any(x.startswith("onboard.intrinsics: 2704x2028 scaled to 480x360") for x in r.info)


def test_init_then_check_lists_every_placeholder(shared_data, quick_session, tmp_path):
    """init from the GoPro MAX clip (its IMU from GPMF), UMI's aruco_config and
    intrinsics, and the simulator's external videos: UMI's ids and sizes are
    filled in, and check names each placeholder and nothing else."""
    s = tmp_path / "mine"
    r = CliRunner().invoke(app, ["init", str(s), "--onboard", str(shared_data / "gopro/max-heromode.mp4"),
                                 "--external", f"cam0={quick_session / 'external/cam0.mp4'}",
                                 "--external", f"cam1={quick_session / 'external/cam1.mp4'}",
                                 "--aruco-config", str(shared_data / "umi/aruco_config.yaml"),
                                 "--intrinsics", str(shared_data / "umi/gopro_intrinsics_2_7k.json"), "--quiet"])
    assert r.exit_code == 0, r.output
    cfg = read_yaml(s / "session.yaml")
    assert cfg["storage_marker"] == {"id": 12, "size_m": 0.16} and cfg["gripper"]["left_finger"] == {"id": 0, "size_m": 0.016}
    assert [m["size_m"] for m in cfg["gripper"]["body_markers"]] == [0.06] * 4
    assert abs(cfg["onboard"]["imu"]["rate_hz"] - 197.5) < 0.5 and (s / "onboard/imu_data.json").is_file()
    rep = run_check(s)
    placeholders = [p for p in rep.problems if "still a placeholder" in p]
    assert len(placeholders) == len(rep.problems) == 4 + 1 + 2 * 3, rep.problems
    assert any("external_cameras.cam1.tag.T_tag_cam: still a placeholder" in p for p in placeholders)
    r = CliRunner().invoke(app, ["check", str(s)])
    assert r.exit_code == 1 and "gripper.tcp_offset_m: still a placeholder" in r.output
    with pytest.raises(AgrumiError, match="exists already"):
        run_init(s, shared_data / "gopro/max-heromode.mp4", {"cam0": quick_session / "external/cam0.mp4", "cam1": quick_session / "external/cam1.mp4"})


def test_check_finds_implausible_values(quick_session, tmp_path):
    """A copy of the quick session with the external intrinsics of another
    resolution, a TCP 2 m away and a missing video: each reported."""
    s = tmp_path / "s"
    shutil.copytree(quick_session, s, ignore=shutil.ignore_patterns("output"))
    cfg = read_yaml(s / "session.yaml")
    cfg["gripper"]["tcp_offset_m"] = [0.0, 0.0, 2.0]
    write_yaml(s / "session.yaml", cfg)
    intr = read_yaml(s / cfg["external_cameras"]["cam1"]["intrinsics"])  # JSON is YAML
    intr["image_width"] = 1280
    import json

    (s / cfg["external_cameras"]["cam1"]["intrinsics"]).write_text(json.dumps(intr))
    problems = run_check(s).problems
    assert any("external_cameras.cam1.intrinsics: calibrated at 1280x450 but the video is 800x450" in p for p in problems), problems
    assert any("gripper.tcp_offset_m: 2.00 m from the camera is implausible" in p for p in problems), problems
    (s / cfg["external_cameras"]["cam0"]["video"]).unlink()
    problems = run_check(s).problems
    assert any("external_cameras.cam0.video: file not found" in p for p in problems), problems


def test_init_needs_a_gopro_mp4_and_two_cameras(quick_session, tmp_path):
    with pytest.raises(AgrumiError, match="no 'GoPro MET' track"):
        run_init(tmp_path / "a", quick_session / "onboard/video.mp4",
                 {"cam0": quick_session / "external/cam0.mp4", "cam1": quick_session / "external/cam1.mp4"})
    with pytest.raises(AgrumiError, match="two or more are needed"):
        run_init(tmp_path / "b", quick_session / "onboard/video.mp4", {"cam0": quick_session / "external/cam0.mp4"})


def test_calibrate_camera_on_a_simulated_charuco_video(tmp_path):
    """A rendered ChArUco video through a known pinhole with distortion: focal
    lengths within 0.5 %, k1 and k2 close, and the JSON it writes is the one
    session.yaml reads; a wrong dictionary is a clear error and writes nothing."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from agrumi.calibrate import BoardSpec
    from agrumi.camera import PinholeCamera
    from agrumi.io import read_pinhole_intrinsics
    from agrumi.sim.external import render_board_video

    true = PinholeCamera(width=640, height=360, fx=350.0, fy=351.0, cx=322.0, cy=178.0, dist=(-0.08, 0.05, 0.0003, -0.0002, 0.0))
    spec = BoardSpec()
    rng = np.random.default_rng(0)
    centre = np.array([spec.squares[0] * spec.square_m / 2, spec.squares[1] * spec.square_m / 2, 0.0])
    poses = []
    for _ in range(60):  # the board swept over the whole view, as the docs tell a user to
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", rng.uniform([-35, -35, -20], [35, 35, 20]), degrees=True).as_matrix()
        T[:3, 3] = rng.uniform([-0.2, -0.1, 0.3], [0.2, 0.1, 0.55]) - T[:3, :3] @ centre
        poses.append(T)
    render_board_video(tmp_path / "board.mp4", true, spec, poses)
    r = CliRunner().invoke(app, ["calibrate-camera", str(tmp_path / "board.mp4"), "-o", str(tmp_path / "cam.json"),
                                 "--step", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    cam = read_pinhole_intrinsics(tmp_path / "cam.json")
    assert (cam.width, cam.height) == (640, 360)
    assert abs(cam.fx - true.fx) / true.fx < 0.005 and abs(cam.fy - true.fy) / true.fy < 0.005, cam
    # the principal point trades off against the board poses' rotation and the
    # tangential terms: a few pixels, not a fraction of one
    assert abs(cam.cx - true.cx) < 3 and abs(cam.cy - true.cy) < 3, cam
    assert abs(cam.dist[0] - true.dist[0]) < 0.005 and abs(cam.dist[1] - true.dist[1]) < 0.01, cam.dist
    bad = CliRunner().invoke(app, ["calibrate-camera", str(tmp_path / "board.mp4"), "-o", str(tmp_path / "x.json"),
                                   "--dictionary", "DICT_4X4_50", "--quiet"])
    assert bad.exit_code == 1 and "ChArUco board: seen in only 0 frames" in bad.output and not (tmp_path / "x.json").exists()


def test_init_from_umi_then_segment_and_evaluate(quick_session, tmp_path):
    """A UMI session layout (a demo's raw_video.mp4, imu_data.json and ORB-SLAM3
    camera_trajectory.csv, a gripper calibration, aruco_config.yaml) made from
    the quick session: init --from-umi makes a session that check passes, that
    segments into the simulator's tasks, and that evaluates the SLAM file."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from agrumi.io import read_json, read_tum, write_umi_camera_trajectory
    from agrumi.realdata import run_init_from_umi
    from agrumi.segment import run_segment

    umi = tmp_path / "umi"
    demo = umi / "demos/demo_C3441328164125_2026.06.01_09.00.00.000000"
    cal = umi / "demos/gripper_calibration_C3441328164125_2026.06.01_08.59.00.000000"
    demo.mkdir(parents=True)
    cal.mkdir(parents=True)
    (demo / "raw_video.mp4").symlink_to(quick_session / "onboard/video.mp4")
    (cal / "raw_video.mp4").symlink_to(quick_session / "onboard/gripper_calibration.mp4")
    shutil.copy(quick_session / "onboard/imu_data.json", demo / "imu_data.json")
    t, xyz, q = read_tum(quick_session / "groundtruth/trajectory.tum")
    G = Rotation.from_euler("z", 30, degrees=True)
    write_umi_camera_trajectory(demo / "camera_trajectory.csv", t, G.apply(xyz), (G * Rotation.from_quat(q)).as_quat(),
                                np.zeros(len(t), bool))
    # UMI's layout of aruco_config.yaml (../shared/data/umi has the real one)
    write_yaml(umi / "aruco_config.yaml", {"aruco_dict": {"predefined": "DICT_4X4_50"},
                                           "marker_size_map": {"default": 0.16, 0: 0.016, 1: 0.016, 12: 0.16}})
    r = CliRunner().invoke(app, ["init", str(tmp_path / "mine"), "--from-umi", str(umi), "--quiet"])
    assert r.exit_code == 0, r.output
    path = tmp_path / "mine" / demo.name / "session.yaml"
    assert path.is_file() and run_check(path.parent).ok, run_check(path.parent).problems
    cfg = read_yaml(path)
    assert np.allclose(cfg["gripper"]["tcp_offset_m"], [0.0, 0.086, 0.21965]) and cfg["external_cameras"] == {}
    seg = run_segment(path.parent)
    truth = read_json(quick_session / "groundtruth/events.json")["tasks"]
    assert len(seg.tasks) == len(truth) == 2
    assert max(abs(a.end_frame - b["end_frame"]) for a, b in zip(seg.tasks, truth)) <= 3
    from agrumi.evaluate import run_evaluate

    ev = run_evaluate(path.parent, gt=quick_session / "groundtruth/trajectory.tum", orbslam=demo / "camera_trajectory.csv")
    assert set(ev.methods) == {"orbslam3"} and ev.methods["orbslam3"]["session"]["translation_m"]["rmse"] < 1e-6
    with pytest.raises(AgrumiError, match="exists and is not empty"):
        run_init_from_umi(tmp_path / "mine", umi)
    with pytest.raises(AgrumiError, match="no demos/demo_"):
        run_init_from_umi(tmp_path / "other", tmp_path)
