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
    # the report counts what the progress bar counts (it said "24 views (24 frames read)" under a bar at 120/120)
    r = CliRunner().invoke(app, ["calibrate-camera", str(tmp_path / "board.mp4"), "-o", str(tmp_path / "cam3.json"), "--step", "3"])
    assert r.exit_code == 0 and "views (of 20 frames searched, 1 in 3 of the 60 decoded)" in r.output, r.output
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
    from agrumi.stages import run_stage

    # as agrumi evaluate runs it: an on-board-only session with no ground
    # truth of its own is refused, and evaluated once --gt gives one
    with pytest.raises(AgrumiError, match="'evaluate' does not apply: no ground truth or motion capture to evaluate against"):
        run_stage("evaluate", path.parent, orbslam=demo / "camera_trajectory.csv")
    ev = run_stage("evaluate", path.parent, gt=quick_session / "groundtruth/trajectory.tum", orbslam=demo / "camera_trajectory.csv")
    assert set(ev.methods) == {"orbslam3"} and ev.methods["orbslam3"]["session"]["translation_m"]["rmse"] < 1e-6
    with pytest.raises(AgrumiError, match="exists and is not empty"):
        run_init_from_umi(tmp_path / "mine", umi)
    with pytest.raises(AgrumiError, match="no demos/demo_"):
        run_init_from_umi(tmp_path / "other", tmp_path)


def _init(shared_data, session, *extra):
    """agrumi init on the GoPro MAX clip (848x480, 16:9) with UMI's files; the
    external videos only need to exist for init, so two real clips stand in."""
    gopro = shared_data / "gopro"
    r = CliRunner().invoke(app, ["init", str(session), "--onboard", str(gopro / "max-heromode.mp4"),
                                 "--external", f"cam0={gopro / 'karma.mp4'}", "--external", f"cam1={gopro / 'karma.mp4'}",
                                 "--aruco-config", str(shared_data / "umi/aruco_config.yaml"),
                                 "--intrinsics", str(shared_data / "umi/gopro_intrinsics_2_7k.json"), "--quiet", *extra])
    assert r.exit_code == 0, r.output
    return session


@pytest.fixture(scope="module")
def fresh_session(shared_data, tmp_path_factory):
    return _init(shared_data, tmp_path_factory.mktemp("fresh") / "mine")


def test_a_fresh_session_segments_and_prints_its_markers(fresh_session, tmp_path):
    """Straight after init, with every placeholder still there: segment reads
    the session (and stops only because this clip shows no finger marker),
    markers prints the fingers, cube and storage on two A4 pages and names the
    two tags it left out; calibrate-rig, which reads the cameras, still stops at
    the first placeholder in one line."""
    r = CliRunner().invoke(app, ["segment", str(fresh_session), "--quiet"])
    assert r.exit_code == 1 and "PLACEHOLDER" not in r.output and "placeholder" not in r.output, r.output
    assert "max-heromode.mp4: no finger marker (ids 0 and 1, DICT_4X4_50) found in any of the 315 frames checked" in r.output, r.output
    r = CliRunner().invoke(app, ["markers", "--pdf", str(tmp_path / "m.pdf"), "--session", str(fresh_session)])
    assert r.exit_code == 0 and "Wrote" in r.output and "2 pages" in r.output, r.output
    import re

    pages = re.findall(rb"/MediaBox \[ 0 0 ([\d.]+) ([\d.]+) \]", (tmp_path / "m.pdf").read_bytes())
    assert [(round(float(w) / 72 * 25.4), round(float(h) / 72 * 25.4)) for w, h in pages] == [(210, 297)] * 2
    from agrumi.pipeline import printable_markers

    notes = []
    labels = [lbl for _, _, lbl in printable_markers(fresh_session, notes)]
    assert [lbl.split(",")[0] for lbl in labels] == [f"DICT_4X4_50 id {i}" for i in (0, 1, 2, 3, 4, 5, 12)]
    assert notes == [f"Not printed: the tag under {c} (external_cameras.{c}.tag): its id or size is still a placeholder in session.yaml"
                     for c in ("cam0", "cam1")]
    r = CliRunner().invoke(app, ["calibrate-rig", str(fresh_session), "--quiet"])
    assert r.exit_code == 1 and "gripper.body_markers.0.T_cam_marker: still a placeholder" in r.output, r.output
    assert "(and 10 more problems)" in r.output and len(r.output.strip().splitlines()) == 1, r.output


def test_check_warns_when_a_calibration_changes_aspect_ratio(fresh_session):
    """UMI's 4:3 2.7K calibration on the MAX's 16:9 848x480 clip is a warning
    (shown although the placeholders fail the check); 4:3 onto 4:3 stays
    information, and a pinhole calibration at another size is a problem."""
    from agrumi.realdata import check_intrinsics_resolution

    r = CliRunner().invoke(app, ["check", str(fresh_session)])
    assert r.exit_code == 1, r.output
    assert (f"warning: {fresh_session / 'session.yaml'}: onboard.intrinsics: a 4:3 calibration (2704x2028) scaled onto a 16:9 "
            "video (848x480)") in r.output, r.output
    assert run_check(fresh_session).warnings and not any("scaled to 848x480" in x for x in run_check(fresh_session).info)
    assert check_intrinsics_resolution((2704, 2028), (480, 360), "onboard.intrinsics") == (
        "info", "onboard.intrinsics: 2704x2028 scaled to 480x360 as UMI scales it")
    assert check_intrinsics_resolution((2704, 2028), (2704, 2028), "x") == ("info", "x: calibrated at 2704x2028, the video's size")
    level, msg = check_intrinsics_resolution((1920, 1080), (854, 480), "x")  # 16:9 and 854x480 are one aspect within 2 %
    assert level == "info", msg
    level, msg = check_intrinsics_resolution((2704, 2028), (1920, 1080), "x")
    assert level == "warning" and msg.startswith("x: a 4:3 calibration (2704x2028) scaled onto a 16:9 video (1920x1080)"), msg
    assert check_intrinsics_resolution((1280, 720), (800, 450), "cam", scalable=False)[0] == "problem"


def test_init_writes_absolute_paths_so_the_session_can_move(shared_data, tmp_path, monkeypatch):
    """Inputs outside the session folder (absolute, or relative to where init
    runs) are written absolute, inputs inside it relative: the moved folder
    still finds every video."""
    s = tmp_path / "a/s"
    (s / "clips").mkdir(parents=True)
    (s / "clips/cal.mp4").symlink_to(shared_data / "gopro/karma.mp4")
    monkeypatch.chdir(shared_data / "gopro")
    r = CliRunner().invoke(app, ["init", str(s), "--onboard", "max-heromode.mp4", "--gripper-calibration", str(s / "clips/cal.mp4"),
                                 "--external", f"cam0={shared_data / 'gopro/karma.mp4'}", "--external", "cam1=karma.mp4", "--quiet"])
    assert r.exit_code == 0, r.output
    cfg = read_yaml(s / "session.yaml")
    assert cfg["onboard"]["video"] == str(shared_data / "gopro/max-heromode.mp4")
    assert cfg["onboard"]["gripper_calibration"] == "clips/cal.mp4" and cfg["onboard"]["imu"]["path"] == "onboard/imu_data.json"
    assert [c["video"] for c in cfg["external_cameras"].values()] == [str(shared_data / "gopro/karma.mp4")] * 2
    moved = tmp_path / "elsewhere/deeper/moved"
    moved.parent.mkdir(parents=True)
    shutil.move(s, moved)
    from agrumi.config import load_session

    sess = load_session(moved, needs="onboard")
    assert sess.path(sess.config.onboard.video).is_file() and sess.path(sess.config.onboard.gripper_calibration).is_file()
    problems = run_check(moved).problems
    assert not any("file not found" in p for p in problems) and len(problems) == 4 + 1 + 2 * 3, problems


def test_init_from_umi_matches_the_calibration_clip_by_camera_serial(shared_data, tmp_path):
    """A UMI demos folder with clips of two GoPros: each demo gets its own
    camera's clip, a demo whose camera has none gets none and a warning that
    says so; the IMU's rate is measured (385 Hz on the HERO5 clip, 197 Hz on
    the MAX), the header names no trajectory file that is not there, and a
    folder that does not exist is reported as such."""
    gopro, demos = shared_data / "gopro", tmp_path / "umi/demos"
    max_demo, hero_demo = demos / "demo_C3353424500199_2019.11.18_15.44.35.333667", demos / "demo_C3441328164125_2017.04.17_19.26.48.133467"
    max_cal = demos / "gripper_calibration_C3353424500199_2019.11.18_15.40.00.000000"
    other_cal = demos / "gripper_calibration_C0000000000001_2019.11.18_15.30.00.000000"
    for d, clip in ((max_demo, "max-heromode.mp4"), (hero_demo, "karma.mp4"), (max_cal, "max-heromode.mp4"),
                    (other_cal, "karma.mp4"), (demos / "mapping", "karma.mp4")):
        d.mkdir(parents=True)
        (d / "raw_video.mp4").symlink_to(gopro / clip)
    from agrumi.gopro import run_imu

    run_imu(gopro / "karma.mp4", hero_demo / "imu_data.json")  # as UMI's 01_extract_gopro_imu.py leaves it
    r = CliRunner().invoke(app, ["init", str(tmp_path / "out"), "--from-umi", str(tmp_path / "umi")])
    assert r.exit_code == 0, r.output
    assert "Wrote 2 sessions" in r.output, r.output
    assert (f"warning: {hero_demo.name}: no gripper calibration clip of camera C3441328164125 in {demos} (clips of cameras: "
            "C0000000000001, C3353424500199); segment calibrates the width from the demo itself") in " ".join(r.output.split()), r.output
    m, h = (read_yaml(tmp_path / "out" / d.name / "session.yaml") for d in (max_demo, hero_demo))
    assert m["onboard"]["gripper_calibration"] == str(max_cal / "raw_video.mp4") and "gripper_calibration" not in h["onboard"]
    assert m["onboard"]["video"] == str(max_demo / "raw_video.mp4") and h["onboard"]["imu"]["path"] == str(hero_demo / "imu_data.json")
    assert abs(h["onboard"]["imu"]["rate_hz"] - 385.115) < 0.01 and abs(m["onboard"]["imu"]["rate_hz"] - 197.455) < 0.01
    header = (tmp_path / "out" / hero_demo.name / "session.yaml").read_text().split("format_version")[0]
    assert "camera_trajectory.csv" in header and "'agrumi evaluate --orbslam'" not in header and "No UMI ORB-SLAM3 trajectory" in header
    assert "no gripper calibration clip of camera C3441328164125" in header
    r = CliRunner().invoke(app, ["init", str(tmp_path / "out2"), "--from-umi", str(tmp_path / "nowhere")])
    assert r.exit_code == 1 and f"agrumi: error: {tmp_path / 'nowhere'}: not found" in r.output, r.output
