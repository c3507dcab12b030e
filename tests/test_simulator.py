"""The simulator against its own ground truth: physics, detectability, events.

These are the properties later stages rely on, checked on one quick session.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agrumi.config import load_session
from agrumi.io import read_csv, read_imu_json, read_json, read_tum
from agrumi.geometry import invert, transform_from_pose
from agrumi.imu import noise_std_discrete
from agrumi.markers import (
    apriltag_detector,
    apriltag_object_corners,
    aruco_detector,
    detect_aruco,
)
from agrumi.video import VideoReader


def load_truth(root):
    s = load_session(root)
    t, xyz, q = read_tum(root / "groundtruth/trajectory.tum")
    imu_gt = read_json(root / "groundtruth/imu.json")
    T = np.stack([transform_from_pose(p, qq) for p, qq in zip(xyz, q)])
    return s, t, T, imu_gt


def imu_at_session_time(root, offset_sign=1.0):
    imu = read_imu_json(root / "onboard/imu_data.json")
    gt = read_json(root / "groundtruth/imu.json")
    b = read_csv(root / "groundtruth/imu_biases.csv", ["t", "bgx", "bax"])
    t_s = imu.gyro.t_s - offset_sign * gt["time_offset_s"]
    bg = np.column_stack([b["bgx"], b["bgy"], b["bgz"]])
    ba = np.column_stack([b["bax"], b["bay"], b["baz"]])
    return t_s, imu.gyro.values, imu.accel.values, bg, ba


def interp(t_new, t, v):
    return np.column_stack([np.interp(t_new, t, v[:, i]) for i in range(v.shape[1])])


def gyro_residual(root, offset_sign=1.0, use_bias=True):
    s, t, T, gt = load_truth(root)
    T_imu_cam = np.asarray(gt["T_imu_cam"])
    R_IC = T_imu_cam[:3, :3]
    # camera body rate between consecutive frames, at the mid-times
    dR = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    w_cam = Rotation.from_matrix(dR).as_rotvec() / np.diff(t)[:, None]
    tm = (t[:-1] + t[1:]) / 2
    t_s, gyro, _, bg, _ = imu_at_session_time(root, offset_sign)
    keep = (tm > 0.2) & (tm < t[-1] - 0.2)
    meas = interp(tm[keep], t_s, gyro - (bg if use_bias else 0))
    return meas - w_cam[keep] @ R_IC.T, gt


def test_gyroscope_matches_the_trajectory_within_the_noise_model(quick_session):
    """Gyro minus true bias equals the angular velocity differentiated from
    trajectory.tum (rotated into the IMU frame), to within the white noise."""
    r, gt = gyro_residual(quick_session)
    sigma = noise_std_discrete(1.5e-3, gt["rate_hz"])
    rms = np.sqrt(np.mean(r**2))
    # interpolation between samples averages the noise down; finite differences
    # at 60 Hz add a little during the twists
    assert rms < 1.3 * sigma, (rms, sigma)
    assert np.abs(r.mean(axis=0)).max() < 0.2 * sigma
    # ignoring the camera-IMU time offset or the bias is visibly wrong
    r_no_offset, _ = gyro_residual(quick_session, offset_sign=0.0)
    assert np.sqrt(np.mean(r_no_offset**2)) > 2 * rms
    r_no_bias, _ = gyro_residual(quick_session, use_bias=False)
    assert np.linalg.norm(r_no_bias.mean(axis=0)) > 3 * np.linalg.norm(r.mean(axis=0)) + 1e-3


def test_accelerometer_matches_the_trajectory_plus_gravity(quick_session):
    """Accelerometer minus true bias equals R^T (a - g) of the IMU origin, with
    a differentiated from trajectory.tum and g the world gravity."""
    s, t, T, gt = load_truth(quick_session)
    T_cam_imu = invert(np.asarray(gt["T_imu_cam"]))
    T_W_I = T @ T_cam_imu
    p = T_W_I[:, :3, 3]
    dt = np.diff(t).mean()
    a = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
    g = np.asarray(gt["gravity_world_m_s2"])
    f = np.einsum("nji,nj->ni", T_W_I[1:-1, :3, :3], a - g)
    tc = t[1:-1]
    t_s, _, accel, _, ba = imu_at_session_time(quick_session)
    keep = (tc > 0.2) & (tc < t[-1] - 0.2)
    r = interp(tc[keep], t_s, accel - ba) - f[keep]
    sigma = noise_std_discrete(1.7e-2, gt["rate_hz"])
    assert np.sqrt(np.mean(r**2)) < 1.3 * sigma
    assert np.abs(r.mean(axis=0)).max() < 0.2 * sigma
    # gravity magnitude, and a world frame that is not level: assuming z up is wrong
    assert np.linalg.norm(g) == pytest.approx(9.80665)
    assert np.degrees(np.arccos(-g[2] / np.linalg.norm(g))) > 10.0


def test_imu_rate_is_off_nominal_and_biases_are_not_zero(quick_session):
    """The 200 Hz IMU runs a little fast or slow and starts with non-zero biases."""
    imu = read_imu_json(quick_session / "onboard/imu_data.json")
    gt = read_json(quick_session / "groundtruth/imu.json")
    assert imu.gyro.rate_hz == pytest.approx(gt["rate_hz"], rel=1e-6)
    assert 0.0005 < abs(gt["rate_hz"] / 200.0 - 1) < 0.005
    assert 0.01 < abs(gt["time_offset_s"]) < 0.05
    _, _, _, bg, ba = imu_at_session_time(quick_session)
    assert np.linalg.norm(bg[0]) > 1e-4 and np.linalg.norm(ba[0]) > 1e-3


def test_events_follow_the_paper_definitions(quick_session):
    """Tasks tile the session from t = 0; each ends when, after its release, the
    camera first gets farther from the storage marker than the leave threshold."""
    s, t, T, gt = load_truth(quick_session)
    ev = read_json(quick_session / "groundtruth/events.json")
    tasks = ev["tasks"]
    assert ev["fps"] == 60.0 and len(tasks) == 2
    assert tasks[0]["start_time"] == 0.0 and tasks[0]["start_frame"] == 0
    thr = s.config.thresholds
    T_W_st = np.asarray(gt["T_world_storage"])
    dist = np.linalg.norm(T[:, :3, 3] - T_W_st[:3, 3], axis=1)
    width = read_csv(quick_session / "groundtruth/gripper_width.csv", ["t", "width_m"])["width_m"]
    for k, task in enumerate(tasks):
        if k:
            assert task["start_time"] == tasks[k - 1]["end_time"]
            assert task["start_frame"] == tasks[k - 1]["end_frame"]
        assert task["start_time"] < task["grasp_time"] < task["release_time"] < task["end_time"]
        e = task["end_frame"]
        assert dist[e] > thr.storage_leave_distance_m >= dist[e - 1]
        assert e == int(np.ceil(task["end_time"] * 60 - 1e-9))
        g, r = (int(round(task[x] * 60)) for x in ("grasp_time", "release_time"))
        assert width[g + 2] < thr.max_fruit_size_m < width[g - 2]
        assert width[r - 2] < thr.max_fruit_size_m < width[r + 2]
        assert dist[r] < thr.storage_leave_distance_m  # released over the crate
        # the twist about the forward axis is fast
        assert task["twist_peak_rad_s"] >= 5.0 and 60 <= abs(task["twist_angle_deg"]) <= 120
    # fully open about 8-9 cm; closed on the apple at its diameter
    assert 0.08 <= width.max() <= 0.09
    assert width.min() == pytest.approx(min(t["apple_diameter_m"] for t in tasks), abs=1e-6)


def test_twists_are_fast_in_the_trajectory(quick_session):
    """The detach twist peaks at >= 5 rad/s in the ground-truth trajectory itself."""
    _, t, T, _ = load_truth(quick_session)
    dR = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    w = np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1) / np.diff(t)
    assert w.max() > 5.0


def onboard_detections(root):
    det = aruco_detector("DICT_4X4_50")
    out = []
    with VideoReader(root / "onboard/video.mp4") as r:
        for f in r.frames():
            out.append(detect_aruco(det, cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)))
    return out


@pytest.fixture(scope="module")
def detections(quick_session):
    return onboard_detections(quick_session)


def test_finger_markers_are_detected_in_95_percent_of_frames(quick_session, detections):
    """OpenCV's ArucoDetector finds both finger markers in >= 95 % of on-board frames."""
    both = np.mean([(0 in d and 1 in d) for d in detections])
    assert both >= 0.95, both


def test_storage_marker_is_detected_when_near_and_facing(quick_session, detections):
    """Near the crate (< 60 cm) with the marker in the central view (< 35 deg off
    axis) and facing the camera (< 60 deg), the storage marker is found."""
    s, t, T, gt = load_truth(quick_session)
    T_W_st = np.asarray(gt["T_world_storage"])
    near = []
    for i in range(len(t)):
        T_C_st = invert(T[i]) @ T_W_st
        p = T_C_st[:3, 3]
        d = np.linalg.norm(p)
        off_axis = np.degrees(np.arccos(p[2] / d))
        facing = np.degrees(np.arccos(-T_C_st[:3, 2] @ p / d))
        near.append(d < 0.6 and off_axis < 35 and facing < 60)
    near = np.array(near)
    found = np.array([12 in d for d in detections])
    assert near.sum() > 60  # the picker really looks at the crate
    assert found[near].mean() >= 0.90, found[near].mean()


def test_each_camera_sees_the_other_cameras_tag_at_its_true_pose(quick_session):
    """pupil-apriltags finds the other camera's tag in most frames, at the pose the
    ground-truth rig and the mounts in session.yaml predict (this pins the tag frame)."""
    s = load_session(quick_session)
    rig = read_json(quick_session / "groundtruth/rig.json")["cameras"]
    det = apriltag_detector()
    for name, cam_cfg in s.config.external_cameras.items():
        other = next(n for n in s.config.external_cameras if n != name)
        oc = s.config.external_cameras[other]
        cam = s.external_camera(name)
        T_true = invert(np.asarray(rig[name]["T_world_cam"])) @ np.asarray(rig[other]["T_world_cam"]) @ invert(oc.tag.T_tag_cam.as_matrix())
        found, errs = 0, []
        with VideoReader(quick_session / cam_cfg.video) as r:
            frames = [f for i, f in enumerate(r.frames()) if i % 3 == 0]
        for f in frames:
            tags = [d for d in det.detect(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)) if d.tag_id == oc.tag.id]
            if not tags:
                continue
            found += 1
            rays = cam.unproject(tags[0].corners)
            # A small far tag leaves IPPE two close solutions; a wrong axis
            # convention would put both of them tens of degrees off.
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(apriltag_object_corners(oc.tag.size_m), rays[:, :2] / rays[:, 2:], np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            errs.append(min(((np.degrees(np.linalg.norm(Rotation.from_matrix(cv2.Rodrigues(rv)[0].T @ T_true[:3, :3]).as_rotvec())), np.linalg.norm(tv.ravel() - T_true[:3, 3]))
                             for rv, tv in zip(rvecs, tvecs))))
        # the picker's arm and swaying leaves hide it at times (71 % measured for
        # the low cam1 of the tests' session, more for a high camera)
        assert found / len(frames) >= 0.65, (name, found / len(frames))
        rot_deg, pos_m = np.median(np.array(errs), axis=0)
        # a 20 cm tag at 2 m spans ~45 px here: its out-of-plane tilt is only
        # known to a few degrees, its position to about a centimetre
        assert pos_m < 0.03 and rot_deg < 8.0, (name, pos_m, rot_deg)


@pytest.mark.parametrize("n_cameras", [2, 3, 4])
def test_every_external_camera_is_tied_into_the_rig(n_cameras):
    """With 2 to 4 cameras, each camera's view holds another camera's tag and the
    sight graph is connected, so one common frame can be found for all of them."""
    from agrumi.sim.scene import build_scene, rig_visibility

    scene = build_scene(np.random.default_rng(4), 2, (1280, 720), n_cameras)
    seen = rig_visibility(scene)
    names = [r.name for r in scene.rigs]
    from scipy.sparse.csgraph import connected_components

    links = np.array([[a != b and (seen[(a, b)] or seen[(b, a)]) for b in names] for a in names])
    assert connected_components(links, directed=False)[0] == 1, seen
    assert all(any(seen[(a, b)] for b in names if b != a) for a in names), seen


def test_a_blackout_leaves_no_marker_to_detect():
    """The occlusion preset's blind windows: frames inside them show no body
    marker and no tag, frames outside do (a merely dimmed scene would still
    show them, and the fusion would never have to bridge anything)."""
    from agrumi.markers import aruco_detector, detect_aruco
    from agrumi.sim import scene as sc
    from agrumi.sim.external import ExternalRenderer
    from agrumi.sim.motion import generate_motion
    from agrumi.sim.presets import PRESETS, get_preset

    assert (PRESETS["occlusion"].blackout_s, PRESETS["occlusion"].blackout_period_s) == (1.0, 5.0)
    p = get_preset("quick")
    rng = np.random.default_rng(0)
    scene = sc.build_scene(rng, p.n_tasks, p.external_size, p.n_external)
    motion = generate_motion(rng, scene, p)
    det = aruco_detector("DICT_4X4_50")
    tags = apriltag_detector()
    for rig in scene.rigs:
        blind = ExternalRenderer(rig, scene, motion, 0.0, 0, [(-1.0, 100.0)], p.external_fps)
        seen = ExternalRenderer(rig, scene, motion, 0.0, 0, [], p.external_fps)
        counts = []
        for r in (blind, seen):
            n = 0
            for i in range(0, 360, 30):
                g = cv2.cvtColor(r.render(i), cv2.COLOR_RGB2GRAY)
                n += len(detect_aruco(det, g)) + len(tags.detect(g))
            counts.append(n)
        assert counts[0] == 0 and counts[1] >= 10, (rig.name, counts)


def test_sessions_vary_over_seeds_as_docs_simulator_says():
    """Per seed, the simulator draws what real sessions vary (docs/simulator.md):
    each camera 1.2-4 m from the workspace, spread over that range; the
    cameras' clocks within +-5 s, of either sign; the picker's twist peaks
    within 3-9 rad/s, slow and fast pickers both; the light from overcast to
    sun. The draws are those of ``simulate`` itself (no rendering)."""
    from agrumi.sim.motion import generate_motion
    from agrumi.sim.presets import PRESETS
    from agrumi.sim.scene import build_scene
    from agrumi.sim.session import draw_lighting, draw_timing

    p = PRESETS["quick"]
    dist, offsets, peaks, gains, tags = [], [], [], [], []
    for seed in range(100, 116):
        rng = np.random.default_rng(seed)
        scene = build_scene(rng, p.n_tasks, p.external_size, p.n_external, p.external_distance_m)
        clocks, _, lead = draw_timing(rng, [r.name for r in scene.rigs])
        motion = generate_motion(rng, scene, p, lead_s=lead)
        light = draw_lighting(rng, len(scene.rigs))
        dist += [float(np.linalg.norm(r.T_S_cam[:3, 3] - scene.workspace_center)) for r in scene.rigs]
        offsets += list(clocks.values())
        peaks += [t.twist_peak_rad_s for t in motion.tasks]
        gains.append(light.gain)
        tags += [r.tag_size for r in scene.rigs]
        # the picker holds still until the last camera runs
        assert motion.keys[1].t >= max(0.0, *clocks.values()), (seed, clocks)
    dist, offsets, peaks = np.array(dist), np.array(offsets), np.array(peaks)
    assert dist.min() >= 1.2 - 1e-6 and dist.max() <= 4.0 + 1e-6, dist
    assert dist.min() < 1.8 and dist.max() > 3.3 and np.ptp(np.percentile(dist, [25, 75])) > 0.5, dist
    assert np.all(np.abs(offsets) <= 5.0) and offsets.min() < -2.5 and offsets.max() > 2.5, offsets
    assert peaks.min() >= 3.0 - 0.2 and peaks.max() <= 9.0 + 0.2, peaks
    assert peaks.min() < 4.5 and peaks.max() > 7.5, peaks
    assert min(gains) < 0.75 and max(gains) > 1.2, gains
    assert len(set(tags)) >= 2, tags  # tag sizes follow the distance


def test_videos_are_byte_identical_whatever_the_number_of_workers(tmp_path):
    """Each frame is seeded by its index and each video is encoded on one
    thread in frame order, so one worker and two give the same files (a
    short piece of every video of a quick session)."""
    import hashlib

    from agrumi.camera import UMI_GOPRO_2_7K
    from agrumi.progress import no_progress
    from agrumi.sim import scene as sc
    from agrumi.sim.external import ExternalRenderer
    from agrumi.sim.motion import generate_motion
    from agrumi.sim.onboard import OnboardRenderer
    from agrumi.sim.presets import get_preset
    from agrumi.sim.session import Lighting, VideoJob, _render_videos

    p = get_preset("quick")
    rng = np.random.default_rng(3)
    scene = sc.build_scene(rng, p.n_tasks, p.external_size, p.n_external)
    motion = generate_motion(rng, scene, p)
    light = Lighting(0.8, 0.2, (1.0, 1.1))
    onboard = OnboardRenderer(UMI_GOPRO_2_7K.scaled(*p.onboard_size), scene, motion, p.onboard_fps, 3, 0.2, True, light)
    digests = []
    for workers in (1, 2):
        d = tmp_path / f"w{workers}"
        d.mkdir()
        jobs = [VideoJob("onboard", onboard, 30, d / "onboard.mp4", p.onboard_fps)]
        for k, rig in enumerate(scene.rigs):
            # a clock 6 s ahead: frames from the middle of the session, where the
            # picker moves, with a blackout
            r = ExternalRenderer(rig, scene, motion, 6.0, 3, [(6.2, 6.3)], p.external_fps, light, light.camera_gain[k])
            jobs.append(VideoJob(rig.name, r, 15, d / f"{rig.name}.mp4", p.external_fps, 20, "ultrafast"))
        _render_videos(jobs, no_progress, workers)
        digests.append({f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(d.iterdir())})
    assert len(digests[0]) == 3 and digests[0] == digests[1], digests

