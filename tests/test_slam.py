"""agrumi slam: ORB-SLAM3 in a child process, its inputs (IMU chunks, the mask,
the settings) and its outputs, checked with numbers; the run itself needs
the optional extra (pyorbslam3, GPL) and is skipped without it."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest

from agrumi import io
from agrumi.slam import (STATE_LOST, STATE_NOT_INITIALIZED, STATE_OK, STATE_RECENTLY_LOST, PassResult, imu_chunks, map_indices,
                         slam_mask, use_saved_trajectory)

HAS_ORBSLAM3 = importlib.util.find_spec("pyorbslam3") is not None
needs_orbslam3 = pytest.mark.skipif(not HAS_ORBSLAM3, reason="pyorbslam3 (agrumi[slam]) not installed")


def test_imu_chunks_give_each_frame_the_samples_since_the_previous_one():
    t_imu = np.arange(0, 1.0, 1 / 200)  # 200 Hz
    t_frames = np.arange(0, 0.9, 1 / 60)
    b = imu_chunks(t_imu, t_frames)
    assert len(b) == len(t_frames) + 1
    for i in range(1, len(t_frames)):
        chunk = t_imu[b[i]:b[i + 1]]
        assert np.all(chunk > t_frames[i - 1]) and np.all(chunk <= t_frames[i] + 1e-12)
        assert 3 <= len(chunk) <= 4  # 200 / 60 samples a frame
    # the first frame gets the period before it (ORB-SLAM3 warns on none; it died on none after an atlas load)
    t_imu2 = np.arange(-0.1, 1.0, 1 / 200)
    b2 = imu_chunks(t_imu2, t_frames)
    first = t_imu2[b2[0]:b2[1]]
    assert 3 <= len(first) <= 4 and np.all(first > -1 / 60 - 1e-12) and np.all(first <= 0)
    # every sample is given once, in order
    assert np.all(np.diff(b2) >= 0)


def test_each_lap_is_on_a_later_clock_than_the_one_before():
    from agrumi.slam import LAP_GAP_S, lap_offset

    t = np.arange(600) / 60
    assert lap_offset(0, t) == 0
    # the second lap's first frame comes LAP_GAP_S after the first lap's last
    assert t[0] + lap_offset(1, t) - t[-1] == pytest.approx(LAP_GAP_S)
    assert lap_offset(2, t) == pytest.approx(2 * lap_offset(1, t))


def test_a_lap_played_backwards_is_on_an_increasing_clock_that_meets_the_next_lap():
    from agrumi.slam import LAP_GAP_S, lap_times

    t = 0.25 + np.arange(600) / 60
    back, fwd = lap_times(0, t, backwards=True), lap_times(1, t)
    played = back[::-1]  # the last frame first
    assert np.all(np.diff(played) > 0) and played[0] == pytest.approx(t[0]) and played[-1] == pytest.approx(t[-1])
    # frame 0 ends the backwards lap and starts the next, LAP_GAP_S later
    assert fwd[0] - back[0] == pytest.approx(LAP_GAP_S) and np.all(np.diff(fwd) > 0)
    np.testing.assert_allclose(lap_times(1, t), t + (t[-1] - t[0] + LAP_GAP_S))


def test_imu_initialisations_are_counted_per_frame_and_resets_by_their_reason():
    """An IMU initialised, its map reset, and initialised again counts twice (the
    state at the end alone would say once, or never); the log's reset reasons
    are counted as ORB-SLAM3 words them."""
    from agrumi.slam import imu_summary, log_events

    on = np.array([0, 0, 1, 1, 1, 0, 0, 1, 1, 0], bool)
    assert imu_summary(on) == {"imu_initializations": 2, "imu_initialized_fraction": 0.5}
    assert imu_summary(np.ones(4, bool))["imu_initializations"] == 1  # initialised from the first frame
    assert imu_summary(np.zeros(4, bool)) == {"imu_initializations": 0, "imu_initialized_fraction": 0.0}
    assert imu_summary(None) == {"imu_initializations": None, "imu_initialized_fraction": None}  # no IMU
    log = ("Fail to track local map!\nIMU is not or recently initialized. Reseting active map...\n"
           "SYSTEM-> Reseting active map in monocular case\nNot enough motion for initializing. Reseting...\n"
           "TRACK: Reset map because local mapper set the bad imu flag \nNot enough motion for initializing. Reseting...\n")
    assert log_events(log + "start VIBA 1\n") == {"lost_before_inertial_ba2": 1, "not_enough_motion_after_imu_init": 2,
                                                  "bad_imu_reset": 1, "inertial_ba1": 1, "inertial_ba2": 0,
                                                  "lost_local_map": 1, "new_map": 0}


def test_slam_frames_carry_the_imu_flag_and_older_files_read(tmp_path):
    t = np.arange(4) / 60
    args = (t, np.array([1, 2, 2, 3]), np.array([False, True, True, False]), np.zeros(4, int), np.array([0, 80, 90, 0]),
            np.array([5.0, 6.0, 7.0, -1.0]))
    io.write_slam_frames(tmp_path / "a.csv", *args, np.array([False, True, True, False]))
    assert io.read_slam_frames(tmp_path / "a.csv")["imu_initialized"].tolist() == [0, 1, 1, 0]
    io.write_slam_frames(tmp_path / "b.csv", *args)  # monocular: no IMU
    assert io.read_slam_frames(tmp_path / "b.csv")["imu_initialized"].tolist() == [0, 0, 0, 0]
    old = "\n".join(ln.rsplit(",", 1)[0] for ln in (tmp_path / "a.csv").read_text().splitlines()) + "\n"
    (tmp_path / "old.csv").write_text(old)  # written before the column existed
    d = io.read_slam_frames(tmp_path / "old.csv")
    assert d["imu_initialized"].tolist() == [0, 0, 0, 0] and d["n_points"].tolist() == [0, 80, 90, 0]


def test_map_indices_count_a_new_map_at_each_reinitialisation():
    s = np.array([STATE_NOT_INITIALIZED] * 3 + [STATE_OK] * 4 + [STATE_RECENTLY_LOST] * 2 + [STATE_OK] * 2
                 + [STATE_LOST, STATE_NOT_INITIALIZED, STATE_NOT_INITIALIZED, STATE_OK, STATE_NOT_INITIALIZED, STATE_OK])
    m = map_indices(s)
    assert m.tolist() == [0] * 12 + [1, 1, 1, 2, 2]


def test_saved_trajectory_replaces_the_tracking_poses_and_moves_the_imu_to_the_camera(tmp_path):
    from scipy.spatial.transform import Rotation

    n = 10
    t_frames = np.arange(n) / 60
    res = PassResult(np.full(n, STATE_OK), np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, int), np.zeros(n))
    rng = np.random.default_rng(0)
    R = Rotation.random(4, random_state=1)
    p = rng.normal(size=(4, 3))
    rows = [f"{t * 1e9:.0f} " + " ".join(f"{v:.9f}" for v in (*pi, *qi)) for t, pi, qi in zip(t_frames[[1, 2, 5, 7]], p, R.as_quat())]
    f = tmp_path / "traj.txt"
    f.write_text("\n".join(rows) + "\n")
    T_imu_cam = np.eye(4)
    T_imu_cam[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    T_imu_cam[:3, 3] = [0.01, 0.02, 0.03]
    assert use_saved_trajectory(res, f, t_frames, T_imu_cam) == 4
    assert res.tracked.tolist() == [i in (1, 2, 5, 7) for i in range(n)]
    T_wb = np.tile(np.eye(4), (4, 1, 1))
    T_wb[:, :3, :3], T_wb[:, :3, 3] = R.as_matrix(), p
    np.testing.assert_allclose(res.T_wc[[1, 2, 5, 7]], T_wb @ T_imu_cam, atol=1e-8)
    # a lap played backwards: its times fall frame by frame, the rows still go to their frames
    from agrumi.slam import lap_times

    back = PassResult(np.full(n, STATE_OK), np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, int), np.zeros(n))
    t_back = lap_times(0, t_frames, backwards=True)
    f.write_text("\n".join(f"{t_back[i] * 1e9:.0f} " + " ".join(f"{v:.9f}" for v in (*pi, *qi))
                           for i, pi, qi in zip([1, 2, 5, 7], p, R.as_quat())) + "\n")
    assert use_saved_trajectory(back, f, t_back, None) == 4
    assert back.tracked.tolist() == [i in (1, 2, 5, 7) for i in range(n)]
    np.testing.assert_allclose(back.T_wc[[1, 2, 5, 7]], T_wb, atol=1e-8)


def test_settings_are_orbslam3s_format(tmp_path):
    from agrumi.camera import UMI_GOPRO_2_7K

    cam = UMI_GOPRO_2_7K.scaled(960, 720)
    path = tmp_path / "s.yaml"
    io.write_orbslam_settings(path, width=960, height=720, fps=59.94, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, k=cam.k,
                              T_imu_cam=np.eye(4), gyro_noise=1.5e-3, accel_noise=1.7e-2, gyro_walk=5e-5, accel_walk=5.5e-3,
                              imu_rate_hz=200, n_features=1500)
    text = path.read_text()
    assert text.startswith("%YAML:1.0\n")
    assert 'Camera.type: "KannalaBrandt8"' in text
    assert "IMU.Frequency: 200.000" in text  # a real: "200" stops ORB-SLAM3 ("must be a real number")
    import cv2

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # OpenCV's reader, which ORB-SLAM3 uses
    assert fs.getNode("Camera1.fx").real() == pytest.approx(cam.fx, abs=1e-6)
    assert fs.getNode("Camera1.k4").real() == pytest.approx(cam.k[3], rel=1e-9)
    assert fs.getNode("ORBextractor.nFeatures").real() == 1500
    np.testing.assert_array_equal(fs.getNode("IMU.T_b_c1").mat(), np.eye(4))


def test_the_mask_hides_the_housing_the_fingers_and_what_stays_fixed_in_the_image(quick_session):
    """What moves with the camera must not reach ORB-SLAM3: the session's
    polygons, every finger-marker corner segment found, and features that
    come back to the same pixel; most of the scene stays visible."""
    from agrumi.config import load_session
    from agrumi.segment import mask_image
    from agrumi.slam import fill_masked, static_features

    s = load_session(quick_session)
    m, what = slam_mask(s, 480, 360)
    assert "fingers" in what and "fixed to the camera" in what
    assert np.all(m[mask_image(480, 360, s.config.onboard.mask_polygons) > 0])
    dets = io.read_tag_detection_pkl(quick_session / "output" / "tag_detection.pkl")
    ids = (s.config.gripper.left_finger.id, s.config.gripper.right_finger.id)
    pts = np.concatenate([np.asarray(d["tag_dict"][i]["corners"]).reshape(-1, 2) for d in dets for i in ids if i in d["tag_dict"]])
    assert len(pts) > 1000
    px = np.clip(np.round(pts).astype(int), 0, [479, 359])
    assert m[px[:, 1], px[:, 0]].all()
    assert 0.2 < m.mean() < 0.45
    # a fixed feature is found, a moving one is not: a bright square fixed in
    # the image over a scene that moves
    import cv2

    rng = np.random.default_rng(0)
    scene = cv2.normalize(cv2.GaussianBlur((rng.random((900, 1200)) * 255).astype(np.uint8), (0, 0), 2), None, 0, 255,
                          cv2.NORM_MINMAX)
    frames = []
    for k in range(20):
        f = scene[k * 7:k * 7 + 720, k * 11:k * 11 + 960].copy()
        f[300:360, 400:460] = 250
        frames.append(f)
    st = static_features(frames, None)
    assert st[300, 400] and st[359, 459] and st.mean() < 0.01
    # the fill follows the scene: no edge at the mask's border
    g = np.tile(np.linspace(0, 255, 300, dtype=np.float32), (200, 1)).astype(np.uint8)
    mm = np.zeros((200, 300), bool)
    mm[50:150, 100:200] = True
    filled = fill_masked(g, mm)
    assert np.abs(filled.astype(int) - g.astype(int))[mm].max() < 30 and np.array_equal(filled[~mm], g[~mm])


# -- ORB-SLAM3 itself ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vocabulary_file(dropout_session, tmp_path_factory, monkeypatch_module):
    """A vocabulary trained on another session than the one tracked: one
    trained on the tracked video would make place recognition optimistic."""
    from agrumi.slam import train_session_vocabulary

    monkeypatch_module.setenv("AGRUMI_CACHE", str(tmp_path_factory.mktemp("cache")))
    out = tmp_path_factory.mktemp("voc") / "voc.txt"
    train_session_vocabulary([dropout_session], out)
    return out


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


@pytest.fixture(scope="module")
def slam_session(quick_session, pristine_output, tmp_path_factory):
    from builders import copy_session

    return copy_session(quick_session, pristine_output, tmp_path_factory.mktemp("slam") / "s")


@needs_orbslam3
def test_a_crash_in_orbslam3_is_one_line_and_keeps_the_frames(slam_session, vocabulary_file, monkeypatch):
    from agrumi.slam import CRASH_ENV

    monkeypatch.setenv(CRASH_ENV, "40")
    p = subprocess.run([sys.executable, "-m", "agrumi", "slam", str(slam_session), "--mode", "mono", "--no-map-first",
                        "--vocabulary", str(vocabulary_file), "-q"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "signal 11 (SIGSEGV)" in lines[0] and "at frame 40 of" in lines[0] and "camera_trajectory.csv" in lines[0]
    assert "Traceback" not in p.stderr
    rows = io.read_umi_camera_trajectory(slam_session / "output" / "slam-mono" / "camera_trajectory.csv")
    frames = io.read_slam_frames(slam_session / "output" / "slam-mono" / "slam_frames.csv")
    n = len(rows["frame_idx"])
    assert n == len(frames["frame"]) and n > 40  # one row per frame of the video, those after the crash lost
    assert np.all(frames["ms"][40:] < 0) and np.all(frames["ms"][:40] > 0)
    meta = json.loads((slam_session / "output" / "slam-mono" / "slam.json").read_text())
    assert "SIGSEGV" in meta["passes"]["track"]["error"] and meta["passes"]["track"]["frames_reported"] == 40
    # the quick preset's 480x360 is below UMI's size for ORB-SLAM3: said, with the sizes
    assert any("480x360, smaller than the 960x720" in w for w in meta["warnings"]), meta["warnings"]


@needs_orbslam3
def test_a_crash_in_the_second_lap_keeps_the_first(slam_session, vocabulary_file, monkeypatch):
    """Mapped first, ORB-SLAM3 dying in the second lap: the first lap is a whole
    trajectory of the session, kept, and the warning says why."""
    from agrumi.slam import CRASH_ENV

    monkeypatch.setenv(CRASH_ENV, "40")
    p = subprocess.run([sys.executable, "-m", "agrumi", "slam", str(slam_session), "--mode", "mono", "--pace", "1",
                        "--vocabulary", str(vocabulary_file), "-q"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "died in the localize pass at frame 40 of" in p.stderr and "the trajectory is the mapping lap's" in p.stderr
    meta = json.loads((slam_session / "output" / "slam-mono" / "slam.json").read_text())
    assert meta["trajectory_from"] == "map"
    assert meta["passes"]["map"]["frames_reported"] == meta["frames"] and meta["passes"]["localize"]["frames_reported"] == 40
    frames = io.read_slam_frames(slam_session / "output" / "slam-mono" / "slam_frames.csv")
    assert len(frames["frame"]) == meta["frames"] and np.all(frames["ms"] > 0)  # every frame of the first lap
    assert frames["tracked"].mean() == pytest.approx(meta["passes"]["map"]["tracked_fraction"])


@pytest.fixture(scope="module")
def umi_size_session(tmp_path_factory):
    """The tests' quick session (conftest.QUICK_SEED) with its on-board videos
    at 960x720, the size UMI runs ORB-SLAM3 at, through ``segment`` (the tasks,
    the fingers' mask). At the quick preset's 480x360 monocular ORB-SLAM3's map
    is wrong throughout on some sessions (quick seed 0: 405 and 474 mm per
    task after Sim(3)); at 960x720 the tasks after the first are within a few
    millimetres (docs/benchmarks.md). On board only, as UMI records
    (``simulate(onboard_only=True)``: the same scene, motion and on-board
    videos, no external camera): ``evaluate`` compares ORB-SLAM3 alone. Its
    cost (pytest --durations, one process, by hand): 40 s for this fixture
    and 64 s for the test, against 34 s for the 480x360 test it replaced;
    the simulator's CPU for the fixture's render, by /usr/bin/time: 68 s with
    the external cameras it never read, 54 s without."""
    from conftest import QUICK_SEED

    from agrumi.sim.session import simulate
    from agrumi.stages import run_stage

    root = tmp_path_factory.mktemp("slam-umi-size") / f"quick-seed{QUICK_SEED}-960x720"
    simulate(root, "quick", seed=QUICK_SEED, onboard_size=(960, 720), onboard_only=True)
    from agrumi.video import VideoReader

    for clip in ("video.mp4", "gripper_calibration.mp4"):
        with VideoReader(root / "onboard" / clip) as r:
            assert (r.width, r.height) == (960, 720)
    run_stage("segment", root)
    return root


def test_an_onboard_only_session_is_the_same_session_without_its_cameras(umi_size_session, quick_session, tmp_path):
    """simulate(onboard_only=True): no external camera in the folder or in
    session.yaml, and the seed's session otherwise (the same motion, tasks and
    IMU as the tests' session with its cameras). With no trajectory to
    compare yet, evaluate says what to run first."""
    from builders import copy_session

    from agrumi.config import load_session
    from agrumi.errors import InputError
    from agrumi.stages import run_stage

    cfg = load_session(umi_size_session).config
    assert cfg.external_cameras == {} and cfg.groundtruth.rig is None
    assert not (umi_size_session / "external").exists() and not list((umi_size_session / "calibration").glob("cam*"))
    for f in ("groundtruth/trajectory.tum", "groundtruth/events.json", "groundtruth/imu.json", "onboard/imu_data.json"):
        assert (umi_size_session / f).read_bytes() == (quick_session / f).read_bytes(), f
    with pytest.raises(InputError, match="on-board only, and no trajectory to evaluate: run 'agrumi slam' first"):
        run_stage("evaluate", copy_session(umi_size_session, None, tmp_path / "s"))


@needs_orbslam3
def test_monocular_orbslam3_tracks_every_task_to_a_few_millimetres(umi_size_session, vocabulary_file):
    """The default, a map first (two laps over the video in one ORB-SLAM3, the
    mapping lap backwards), at UMI's size. ORB-SLAM3 is multi-threaded and not
    deterministic: margins. One row per frame on the session clock, most
    frames of the kept lap tracked, and every task within a few centimetres
    of the truth once aligned with a scale (monocular: no scale of its own).

    The first task is where a mapping lap played forwards began its map, and
    there monocular ORB-SLAM3 got the scale wrong on some sessions (quick
    seed 1 at 960x720: 67-73 mm in every run, seed 0 48.7 mm; the later tasks
    within 3 mm): the mapping lap now plays backwards (slam.MAP_BACKWARDS),
    and those two tasks were 0.8 and 1.1 mm. Measured on this session at
    960x720, pace 1, forwards (hand runs, alone and with a core taken by a
    render): 99.9 % tracked, the first task 3.1-4.1 mm, the second 0.8-1.8 mm."""
    from agrumi.evaluate import markdown_table
    from agrumi.slam import run_slam
    from agrumi.stages import run_stage

    r = run_slam(umi_size_session, mode="mono", vocabulary=vocabulary_file, pace=1.0)
    assert list(r.passes) == ["map", "localize"]
    assert not any("died" in w or "could not save" in w or "smaller than" in w for w in r.warnings), r.warnings
    assert all(p["frames_reported"] == p["frames"] and p["error"] is None for p in r.passes.values())
    assert r.tracked_fraction >= 0.5, r.passes
    assert r.passes["localize"]["poses_from"] == "saved trajectory"
    out = umi_size_session / "output" / "slam-mono"
    meta = json.loads((out / "slam.json").read_text())
    assert meta["trajectory_from"] == "localize" and meta["map_first"] is True and meta["map_lap"] == "backwards"
    t, xyz, q = io.read_tum(umi_size_session / "groundtruth" / "trajectory.tum")
    d = io.read_umi_camera_trajectory(out / "camera_trajectory.csv")
    assert np.allclose(d["timestamp"], t, atol=1e-6)  # one row per frame, on the session clock
    e = run_stage("evaluate", umi_size_session)  # as agrumi evaluate runs it: ORB-SLAM3 alone, on board only
    assert list(e.methods) == ["orbslam3-mono"]
    m = e.methods["orbslam3-mono"]
    assert m["alignment"] == "sim3" and len(m["tasks"]) == len(e.tasks) >= 2
    frames = io.read_slam_frames(out / "slam_frames.csv")
    for task, st in zip(e.tasks, m["tasks"]):
        inside = (frames["t"] >= task["start_time"]) & (frames["t"] <= task["end_time"])
        assert st["tracked_fraction"] == pytest.approx(frames["tracked"][inside].mean())
        assert "task_aligned_se3" in st and "task_aligned_sim3" in st
        sim3 = st["task_aligned_sim3"]
        assert st["tracked_fraction"] >= 0.8, (task["index"], st["tracked_fraction"])
        # the failure this catches is a wrong map: 474-512 mm on quick seed 0 at 480x360
        assert sim3["translation_m"]["rmse"] < 0.03 and sim3["rotation_deg"]["rmse"] < 2.0, (task["index"], sim3)
    table = markdown_table(e).split("frames tracked")[1]  # the per-task ORB-SLAM3 table
    for task, st in zip(e.tasks, m["tasks"]):
        assert f"| orbslam3-mono | {task['index']} | {st['tracked_fraction']:.0%} |" in table


@needs_orbslam3
def test_a_bad_vocabulary_is_refused_before_orbslam3_starts(slam_session, tmp_path):
    bad = tmp_path / "voc.txt"
    bad.write_text("10 4 0 0\n0 1 " + " ".join(["0"] * 32) + " 1.0")
    p = subprocess.run([sys.executable, "-m", "agrumi", "slam", str(slam_session), "--vocabulary", str(bad), "-q"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1
    assert p.stderr.strip().count("\n") == 0 and "L >= 5" in p.stderr and str(bad) in p.stderr


@needs_orbslam3
def test_a_backwards_mapping_lap_is_refused_with_an_imu(slam_session):
    from agrumi.errors import InputError
    from agrumi.slam import run_slam

    with pytest.raises(InputError, match="only in mono"):
        run_slam(slam_session, mode="mono-inertial", map_backwards=True)


@needs_orbslam3
def test_demo_with_slam_compares_orbslam3_in_both_modes_per_task(vocabulary_file, quick_session, pristine_output, tmp_path,
                                                                 monkeypatch):
    """``agrumi demo --slam`` as a user runs it, on the quick preset: the
    pipeline, ORB-SLAM3 in both modes, then evaluate again, with ORB-SLAM3 per
    task beside agrumi's methods in evaluation.json, in the table printed and
    in the timings. Fed as fast as it goes (``--slam-pace 0``) to keep the
    test short; its accuracy is the test above's (480x360 is below UMI's size,
    which the demo warns about). The vocabulary is the module's, given as
    ORBvoc.txt would be (PYORBSLAM3_VOCAB), so nothing is trained here. Its
    cost (pytest --durations, one process, by hand): 82-94 s; the
    mono-inertial test whose checks it took over cost 27 s; on the reused
    session (below), 68 s, with the shared session made before it: the
    render it no longer makes was about 40 CPU s.

    The folder holds the tests' session (conftest's demo, the same preset and
    seed), untouched: the demo reuses it instead of rendering it again, as it
    would for a user who ran ``agrumi demo`` first, and its stages then give
    what they gave there."""
    from builders import copy_session
    from conftest import QUICK_SEED

    monkeypatch.setenv("PYORBSLAM3_VOCAB", str(vocabulary_file))
    out = copy_session(quick_session, None, tmp_path / "demo")
    p = subprocess.run([sys.executable, "-m", "agrumi", "demo", str(out), "--preset", "quick", "--seed", str(QUICK_SEED),
                        "--slam", "--slam-pace", "0"], capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    # the 480x360 warning reaches the user, once per mode, each one line
    warned = sorted(ln for ln in p.stderr.splitlines() if "480x360, smaller than the 960x720" in ln)
    assert sorted(ln.split(":")[1] for ln in warned) == [" ORB-SLAM3 mono", " ORB-SLAM3 mono-inertial"], p.stderr
    assert all(ln.startswith("warning: ") for ln in warned)
    ev = json.loads((out / "output" / "evaluation.json").read_text())
    tasks = json.loads((out / "groundtruth" / "events.json").read_text())["tasks"]
    assert {"smoother", "orbslam3-mono", "orbslam3-mono-inertial"} <= set(ev["methods"])
    for mode, lap in (("mono", "backwards"), ("mono-inertial", "forwards")):
        meta = json.loads((out / "output" / f"slam-{mode}" / "slam.json").read_text())
        assert meta["pace"] == 0 and meta["map_lap"] == lap and meta["vocabulary"]["source"] != "trained", meta["vocabulary"]
        frames = io.read_slam_frames(out / "output" / f"slam-{mode}" / "slam_frames.csv")
        st = ev["methods"][f"orbslam3-{mode}"]["tasks"]
        assert len(st) == len(ev["tasks"]) >= 2
        for task, s in zip(ev["tasks"], st):
            inside = (frames["t"] >= task["start_time"]) & (frames["t"] <= task["end_time"])
            assert s["tracked_fraction"] == pytest.approx(frames["tracked"][inside].mean())
            assert f"| orbslam3-{mode} | {task['index']} | {s['tracked_fraction']:.0%} |" in p.stdout
    assert len(ev["tasks"]) == len(tasks)
    for step in ("simulate: reused", "slam: vocabulary", "slam mono", "slam mono-inertial", "evaluate with ORB-SLAM3"):
        assert f"│ {step} " in p.stdout, step
    assert "Stages run: simulate (reused), load session, segment," in p.stdout
    first = json.loads((pristine_output / "evaluation.json").read_text())
    assert ev["methods"]["smoother"] == first["methods"]["smoother"] and ev["tasks"] == first["tasks"]
    # mono-inertial: the IMU on the session clock, the IMU's state per frame
    # agreeing with slam.json's count of initialisations, the log's reasons
    # counted. How well it tracks is not asserted (docs/benchmarks.md:
    # ORB-SLAM3's early-IMU rules reset its maps on these sessions)
    from agrumi.slam import LOG_EVENTS, imu_summary

    d = out / "output" / "slam-mono-inertial"
    frames = io.read_slam_frames(d / "slam_frames.csv")
    meta = json.loads((d / "slam.json").read_text())
    lap = meta["passes"][meta["trajectory_from"]]
    assert meta["imu_time_offset_s"] is not None and meta["frames"] == len(frames["frame"]) == lap["frames_reported"]
    on = frames["imu_initialized"].astype(bool)
    assert imu_summary(on) == {k: lap[k] for k in ("imu_initializations", "imu_initialized_fraction")}
    # every reason counted (log_events is checked on known lines above); ORB-SLAM3 began a map at least once
    assert set(meta["orbslam3_log"]) == set(LOG_EVENTS) and (d / "orbslam3.log").is_file()
    assert lap["maps"] >= 1 and meta["orbslam3_log"]["new_map"] >= 1
    rows = io.read_umi_camera_trajectory(d / "camera_trajectory.csv")
    assert np.array_equal(~frames["tracked"].astype(bool), rows["is_lost"].astype(bool))
