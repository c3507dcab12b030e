"""agrumi track on the quick preset (seed 1) against its ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from builders import copy_session
from typer.testing import CliRunner

from agrumi.cli import app
from agrumi.config import load_session
from agrumi.errors import InputError
from agrumi.evaluation import interpolate_poses, trajectory_errors
from agrumi.io import (
    read_csv,
    read_imu_json,
    read_json,
    read_rig_json,
    read_tum,
    read_umi_camera_trajectory,
)
from agrumi.clocksync import body_rates, estimate_time_offset, local_minima
from agrumi.fusion import (
    ImuSamples,
    PoseMeasurements,
    check_imu,
    check_overlap,
    interpolate_markers,
)
from agrumi.pipeline import track_errors
from agrumi.track import load_track_inputs, run_track, track_with


def _truth(session_dir):
    imu = read_json(session_dir / "groundtruth/imu.json")
    rig = read_rig_json(session_dir / "groundtruth/rig.json")
    return imu, {n: off for n, (_, off) in rig.items()}


def test_time_offset_from_exact_rates_is_exact(quick_session):
    """The gyro against rates from the true trajectory, sampled like an external
    camera (30 Hz, 0.1 s windows): the IMU's true offset to 0.5 ms."""
    s = load_session(quick_session)
    truth, _ = _truth(quick_session)
    imu = read_imu_json(s.path(s.config.onboard.imu.path))
    tg, xyz, q = read_tum(s.path(s.config.groundtruth.trajectory))
    t = np.arange(0.5, tg[-1] - 0.5, 1 / 30)
    _, R, _ = interpolate_poses(t, tg, xyz, q)
    ta, tb, w = body_rates(t, R, 1.5 / 30, lag=3)
    R_ic = np.asarray(truth["T_imu_cam"])[:3, :3]
    e = estimate_time_offset(imu.gyro.t_s, imu.gyro.values, ta, tb, w @ R_ic.T)
    assert abs(e.offset_s - truth["time_offset_s"]) < 5e-4, (e, truth["time_offset_s"])
    assert e.std_s < 1e-3
    # a rotation the gyro cannot have made (no frame change) does not match it
    wrong = estimate_time_offset(imu.gyro.t_s, imu.gyro.values, ta, tb, w)
    assert wrong.rms_rad_s > 10 * e.rms_rad_s


def test_track_recovers_the_clock_offsets(demo_result):
    """time_offsets.json against the simulator's offsets: the IMU's to the
    session clock (from the video's roll against the gyro) and every camera's
    within 2 ms (the forward filter's innovations; the rates alone are 3-4 ms
    off here), each with a decisive margin and no warning."""
    root = demo_result.session
    truth, cams = _truth(root)
    off = read_json(root / "output/time_offsets.json")
    assert abs(off["imu"]["time_offset_s"] - truth["time_offset_s"]) < 0.002, off["imu"]
    # margin None: the cost had a single minimum over the search
    assert off["imu"]["method"].startswith("on-board video") and (off["imu"]["margin"] or 9) > 1.5, off["imu"]
    assert off["warnings"] == [], off["warnings"]
    for cam, c in off["cameras"].items():
        assert c["method"].startswith("forward filter's innovations"), c
        assert abs(c["relative_to_imu_s"] - (cams[cam] + truth["time_offset_s"])) < 0.002, (cam, c)
        # the rates' estimate is kept beside it, and was the worse
        rates_err = abs(c["rates"]["relative_to_imu_s"] - (cams[cam] + truth["time_offset_s"]))
        assert rates_err > abs(c["relative_to_imu_s"] - (cams[cam] + truth["time_offset_s"])), (cam, c)
        assert abs(c["clock_offset_s"] - cams[cam]) < 0.002, (cam, c)
        assert 0 < c["std_s"] < 0.002 and (c["margin"] or 9) > 1.5, c
    # the session.yaml value (0) is 25 ms off: the estimate is an improvement
    assert abs(off["imu"]["nominal_s"] - truth["time_offset_s"]) > 0.02


def test_smoother_beats_the_filter_rl_and_the_markers(demo_result):
    """World-frame errors, no alignment (quick preset): the smoother within 10 mm
    and 0.8 deg RMSE, and better than interpolated marker poses in both; the
    smoother and the ESKF both better than rl and the markers in position."""
    e = demo_result.track_errors
    assert set(e) == {"smoother", "eskf", "rl", "markers"}
    sm, ek, rl, mk = e["smoother"], e["eskf"], e["rl"], e["markers"]
    # the issue: both beat robot_localization's EKF and the markers
    assert max(sm[0], ek[0]) < min(rl[0], mk[0]), e
    assert sm[0] < 0.010 and sm[2] < 0.8, sm
    assert sm[0] < mk[0] and sm[2] < mk[2] / 4, (sm, mk)
    assert sm[0] < ek[0] and sm[2] <= ek[2], (sm, ek)
    assert ek[2] < mk[2] / 4, (ek, mk)  # the IMU carries the rotation through occlusions and twists
    assert mk[3] > 20  # the marker-only baseline visibly fails in the fast twists


def test_fusion_with_the_true_offsets(quick_session):
    """With the clocks known, what the fusion itself achieves on the quick
    preset: smoother <= 3 mm / 0.5 deg RMSE, ESKF <= 6 mm (5.0 measured: 7 rad/s twists), markers >= 2x worse;
    gravity within 0.1 m/s^2 of the truth."""
    s = load_session(quick_session)
    truth, cams = _truth(quick_session)
    inputs = load_track_inputs(quick_session)
    offsets = {"imu": {"time_offset_s": truth["time_offset_s"]}, "cameras": {c: {"clock_offset_s": o} for c, o in cams.items()}}
    sm, ek, mk = (track_with(inputs, offsets, m) for m in ("smoother", "eskf", "markers"))
    e_sm, e_ek, e_mk = (track_errors(s, r) for r in (sm, ek, mk))  # (pos RMSE, max, rot RMSE, max)
    assert e_sm[0] <= 0.003 and e_sm[2] <= 0.5, e_sm
    assert e_ek[0] <= 0.006, e_ek
    assert e_mk[0] >= 2 * e_sm[0] and e_mk[2] >= 2 * e_sm[2], (e_mk, e_sm)
    assert np.linalg.norm(sm.gravity - truth["gravity_world_m_s2"]) < 0.1, sm.gravity
    # the gyro bias (3 mrad/s on y in this session, so zero would fail) to 1.5 mrad/s
    b = np.loadtxt(quick_session / "groundtruth/imu_biases.csv", delimiter=",", skiprows=1)
    assert np.linalg.norm(np.asarray(sm.imu_bias["gyro_rad_s"]) - np.median(b[:, 1:4], axis=0)) < 1.5e-3, sm.imu_bias
    assert sm.accepted > 300 and sm.rejected < sm.accepted / 3


def test_smoother_bridges_a_one_second_blackout(quick_session):
    """Every camera's poses removed from 6 to 7 s (the occlusion issue's 1-s
    blackout), clocks known: inside the gap the smoother stays within 1 cm
    (the issue asks 2 cm) where the forward filter and the interpolated
    markers drift further, and the smoother's std grows there."""
    from dataclasses import replace

    from agrumi.clocksync import CameraPoses

    s = load_session(quick_session)
    truth, cams = _truth(quick_session)
    inputs = load_track_inputs(quick_session)
    offsets = {"imu": {"time_offset_s": truth["time_offset_s"]}, "cameras": {c: {"clock_offset_s": o} for c, o in cams.items()}}

    def blind(c: CameraPoses, off: float) -> CameraPoses:
        keep = (c.t + off < 6.0) | (c.t + off > 7.0)
        return CameraPoses(c.t[keep], c.p[keep], c.R[keep], c.cov[keep], c.n_markers[keep])

    gapped = replace(inputs, cameras={c: blind(cp, cams[c]) for c, cp in inputs.cameras.items()})
    tg, xyz, q = read_tum(s.path(s.config.groundtruth.trajectory))
    worst = {}
    for method in ("smoother", "eskf", "markers"):
        r = track_with(gapped, offsets, method)
        ep, _, _, inside = trajectory_errors(r.t, r.T_world_cam, tg, xyz, q)
        gap = ((r.t > 6.0) & (r.t < 7.0))[inside]
        worst[method] = ep[gap].max()
        if method == "smoother":
            assert r.since_update[(r.t > 6.2) & (r.t < 6.8)].min() > 0.2
            assert np.median(r.pos_std[(r.t > 6.2) & (r.t < 6.8)]) > 2 * np.median(r.pos_std[(r.t < 5.5) | (r.t > 7.5)])
    assert worst["smoother"] < 0.010, worst
    assert worst["eskf"] > 2 * worst["smoother"] and worst["markers"] > 2 * worst["smoother"], worst


def test_track_outputs(demo_result):
    """One row per on-board frame in every file; UMI's CSV header, booleans and
    lost rows; the TCP moved by tcp_offset_m in the camera frame."""
    root = demo_result.session
    s = load_session(root)
    n = len(read_csv(root / "output/signals.csv", ["t"])["t"])
    t, xyz, q = read_tum(root / "output/trajectory.tum")
    assert len(t) == n and np.allclose(np.diff(t), t[1] - t[0])
    tt, txyz, tq = read_tum(root / "output/tcp_trajectory.tum")
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(q).as_matrix()
    np.testing.assert_allclose(txyz, xyz + R @ np.asarray(s.config.gripper.tcp_offset_m), atol=2e-8)
    np.testing.assert_allclose(tq, q)
    csv = read_umi_camera_trajectory(root / "output/camera_trajectory.csv")
    assert len(csv["frame_idx"]) == n and (csv["frame_idx"] == np.arange(n)).all()
    ok = ~csv["is_lost"]
    np.testing.assert_allclose(np.column_stack([csv["x"], csv["y"], csv["z"]])[ok], xyz[ok], atol=1e-8)
    assert (csv["state"][ok] == 2).all() and (csv["state"][~ok] == 1).all()
    assert (np.column_stack([csv[k] for k in ("x", "y", "z", "q_x", "q_y", "q_z", "q_w")])[~ok] == 0).all()
    assert ok.mean() > 0.95
    header = (root / "output/camera_trajectory.csv").read_text().splitlines()[0]
    assert header == "frame_idx,timestamp,state,is_lost,is_keyframe,x,y,z,q_x,q_y,q_z,q_w"
    qual = read_csv(root / "output/trajectory_quality.csv", ["t", "pos_std_m", "rot_std_deg", "since_update_s"])
    assert len(qual["t"]) == n and (qual["pos_std_m"] > 0).all() and np.median(qual["pos_std_m"]) < 0.01
    off = read_json(root / "output/time_offsets.json")
    assert off["method"] == "smoother" and len(off["gravity_world_m_s2"]) == 3


def test_cli_track(quick_session, pristine_output, tmp_path):
    s = copy_session(quick_session, pristine_output, tmp_path / "s")
    r = CliRunner().invoke(app, ["track", str(s), "--quiet"])
    assert r.exit_code == 0, r.output
    assert r.output == ""
    r = CliRunner().invoke(app, ["track", str(s), "--method", "kalman", "--quiet"])
    assert r.exit_code != 0 and "--method: 'kalman' is not one of smoother, eskf, rl, markers" in r.output


def test_bad_imu_and_poses_are_clear_errors(tmp_path, quick_session):
    t = np.arange(100) * 0.005
    z = np.zeros((100, 3))
    back = t.copy()
    back[50] = back[48]
    with pytest.raises(InputError, match=r"IMU: timestamps go backwards or repeat at sample 50 \(from 0\) \(t = 0.240000 s"):
        check_imu(back, 0.1)
    gap = t.copy()
    gap[60:] += 0.5
    with pytest.raises(InputError, match=r"a gap of 0.505 s from t = 0.295 s \(sample 59\), longer than the 0.1 s limit"):
        check_imu(gap, 0.1)
    meas = PoseMeasurements(np.array([5.0, 6.0]), np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), np.tile(np.eye(6), (2, 1, 1)), np.zeros(2))
    with pytest.raises(InputError, match=r"no overlap in time: the IMU covers 0.000..0.495 s and the poses 5.000..6.000 s"):
        check_overlap(ImuSamples(t, z, z), meas)
    # a session with no marker poses yet says which stage to run
    import shutil

    dst = tmp_path / "s"
    shutil.copytree(quick_session, dst, ignore=shutil.ignore_patterns("marker_poses.csv"))
    with pytest.raises(InputError, match=r"marker_poses.csv: no marker poses \(run 'agrumi localize"):
        run_track(dst)


def test_a_camera_too_rarely_seen_to_time_is_left_out(tmp_path, quick_session):
    """A camera with fewer than 30 poses cannot be timed: its poses are dropped,
    with a warning, and the others still give a trajectory; one with few
    two-marker frames but enough poses is timed from its single-marker ones."""
    import shutil

    dst = tmp_path / "s"
    shutil.copytree(quick_session, dst)
    lines = (dst / "output/marker_poses.csv").read_text().splitlines()
    cam1 = [x for x in lines[1:] if x.startswith("cam1,")]
    posed = [x for x in cam1 if int(x.split(",")[10]) >= 1 and x.split(",")[12] == "0"]
    kept = [lines[0]] + [x for x in lines[1:] if x.startswith("cam0,")] + posed[:25]
    (dst / "output/marker_poses.csv").write_text("\n".join(kept) + "\n")
    r = run_track(dst)
    c1 = r.offsets["cameras"]["cam1"]
    assert c1["clock_offset_s"] is None and "only 25 frames with a body-marker pose" in c1["dropped"]
    assert any(w.startswith("cam1: not used") for w in r.offsets["warnings"])
    assert r.offsets["cameras"]["cam0"]["clock_offset_s"] is not None
    pos_rmse, _, rot_rmse, _ = track_errors(load_session(dst), r)
    assert pos_rmse < 0.02 and rot_rmse < 1.0, (pos_rmse, rot_rmse)
    # cam1's single-marker poses alone (every two-marker frame removed) still time it
    _, cams = _truth(quick_session)
    truth_imu, _ = _truth(quick_session)
    single = [x for x in cam1 if int(x.split(",")[10]) <= 1]
    (dst / "output/marker_poses.csv").write_text("\n".join([lines[0]] + [x for x in lines[1:] if x.startswith("cam0,")] + single) + "\n")
    r = run_track(dst)
    c1 = r.offsets["cameras"]["cam1"]
    assert c1["method"].startswith("forward filter's innovations"), c1
    assert c1["rates_from"] is None or c1["rates_from"].startswith("every pose"), c1
    # single-marker rotations are noisier than two-marker ones (3.1 ms measured)
    assert abs(c1["clock_offset_s"] - cams["cam1"]) < 0.005, (c1, cams)
    # with no camera left, a clear error
    (dst / "output/marker_poses.csv").write_text("\n".join([lines[0]] + posed[:25]) + "\n")
    with pytest.raises(InputError, match="no camera can be timed against the IMU: cam1: only"):
        run_track(dst)


def test_local_minima_are_separated_and_ordered():
    """local_minima keeps the lowest minima, best first, none closer than the
    separation, and skips the infinite (uncovered) shifts."""
    grid = np.arange(0, 1.0, 0.01)
    cost = np.cos(2 * np.pi * 5 * grid) + 0.1 * grid  # minima every 0.2 s, rising
    cost[:5] = np.inf
    m = local_minima(grid, cost, k=3, separation_s=0.05)
    assert [round(o, 2) for o, _ in m] == [0.1, 0.3, 0.5]
    assert m[0][1] < m[1][1] < m[2][1]
    assert local_minima(grid, np.full(len(grid), np.inf)) == []


def test_repeated_motion_does_not_fool_the_camera_clock():
    """Harvesting repeats: a camera 3.21 s late on a gyro that twists the same
    way every 2 s (plus a little variety), started long before the IMU, is
    found among the rates' near-equal minima by the gyro attitude, with a
    margin; on exactly periodic motion the margin says the choice is
    ambiguous."""
    from scipy.spatial.transform import Rotation

    from agrumi.clocksync import AMBIGUOUS_MARGIN, CameraPoses, camera_offset

    rng = np.random.default_rng(4)
    t_g = np.arange(0, 30, 1 / 200)

    def rate(t, variety):
        a = 1 + variety * np.sin(0.37 * t)  # each repetition a little different
        return np.stack([0.3 * np.sin(2 * np.pi * t / 2.0), 0.2 * np.cos(2 * np.pi * t / 4.0) * variety,
                         6 * a * np.exp(-((t % 2.0) - 1.0) ** 2 / 0.02)], axis=1)

    for variety, decisive in ((0.3, True), (0.0, False)):
        w = rate(t_g, variety)
        R = np.empty((len(t_g), 3, 3))
        R[0] = np.eye(3)
        steps = Rotation.from_rotvec(w[:-1] / 200).as_matrix()
        for k in range(len(t_g) - 1):
            R[k + 1] = R[k] @ steps[k]
        d_true = 3.21  # IMU time - camera time
        # the camera was started 11 s before the IMU: a third of its poses
        # fall before the IMU's first sample (they show whatever it saw then)
        t_cam = np.arange(-11.0, 26, 1 / 30)
        idx = np.clip(np.searchsorted(t_g, t_cam + d_true), 0, len(t_g) - 1)
        noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.3), (len(t_cam), 3))).as_matrix()
        cov = np.tile(np.diag([1e-6] * 3 + [np.radians(0.3) ** 2] * 3), (len(t_cam), 1, 1))
        cam = CameraPoses(t_cam, np.zeros((len(t_cam), 3)), R[idx] @ noise, cov, np.full(len(t_cam), 2))
        imu = ImuSamples(t_g, w + rng.normal(0, 0.01, w.shape), np.zeros_like(w))
        r = camera_offset(imu, cam, np.eye(3), center=0.0)
        if decisive:
            assert abs(r["estimate"].offset_s - d_true) < 0.003, r["candidates"]
            assert r["margin"] > AMBIGUOUS_MARGIN, r["margin"]
        else:
            # exactly periodic (2 s): candidates 2 s apart fit alike
            assert r["margin"] < AMBIGUOUS_MARGIN, r["candidates"]


def test_a_camera_that_sees_two_markers_only_while_still_is_still_timed():
    """A camera started 3.2 s before the IMU that sees two body markers mostly
    while the gripper is still (before the IMU runs, and at the end; 0.15 s of
    the motion), and single markers now and then in the motion: the shifts
    that keep most motion over the IMU are all wrong (9.8, 5.0 and 0.2 s
    off before the fix, on these three seeds), and the truth, which keeps
    little, is still judged, and chosen by the attitude over every pose. The
    attitude refinement that follows takes it to the millisecond."""
    from scipy.spatial.transform import Rotation

    from agrumi.clocksync import CameraPoses, camera_offset

    t_g = np.arange(0, 14, 1 / 200)
    on = ((t_g > 1.0) & (t_g < 12.0)).astype(float)
    w = on[:, None] * np.stack([0.8 * np.sin(2.1 * t_g), 0.6 * np.cos(1.3 * t_g + 0.4),
                                3 * np.sin(2 * np.pi * t_g / 2.5) * (1 + 0.3 * np.sin(0.7 * t_g))], axis=1)
    R = np.empty((len(t_g), 3, 3))
    R[0] = np.eye(3)
    steps = Rotation.from_rotvec(w[:-1] / 200).as_matrix()
    for k in range(len(t_g) - 1):
        R[k + 1] = R[k] @ steps[k]
    d_true = -3.2  # IMU time - camera time
    t_cam = np.arange(0.0, 17.0, 1 / 30)
    t_imu = t_cam + d_true
    for seed in (7, 8, 9):
        rng = np.random.default_rng(seed)
        seen2 = (t_imu < 0.8) | (t_imu > 12.2) | ((t_imu > 5.0) & (t_imu < 5.15))
        seen1 = (t_imu > 1.5) & (t_imu < 11.5) & (rng.random(len(t_cam)) < 0.15)
        keep = seen2 | seen1
        idx = np.clip(np.searchsorted(t_g, t_imu[keep]), 0, len(t_g) - 1)  # before the IMU: still, as at its start
        n = int(keep.sum())
        sd = np.where(seen2[keep], np.radians(0.5), np.radians(1.5))  # a far camera: noisy rotations
        noise = Rotation.from_rotvec(rng.normal(0, 1, (n, 3)) * sd[:, None]).as_matrix()
        cov = np.zeros((n, 6, 6))
        cov[:, :3, :3] = 1e-6 * np.eye(3)
        cov[:, 3:, 3:] = sd[:, None, None] ** 2 * np.eye(3)
        cam = CameraPoses(t_cam[keep], np.zeros((n, 3)), R[idx] @ noise, cov, np.where(seen2[keep], 2, 1))
        imu = ImuSamples(t_g, w + rng.normal(0, 0.01, w.shape), np.zeros_like(w))
        r = camera_offset(imu, cam, np.eye(3), center=0.0)
        assert abs(r["estimate"].offset_s - d_true) < 0.03, (seed, r["candidates"])


def test_marker_baseline_keeps_the_better_of_two_poses_at_one_instant():
    """Two cameras at the same instant: the baseline interpolates through the pose
    with the smaller covariance, not whichever came first."""
    R = np.tile(np.eye(3), (4, 1, 1))
    p = np.array([[0, 0, 0], [5, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    cov = np.stack([np.eye(6), 9 * np.eye(6), np.eye(6), np.eye(6)])
    meas = PoseMeasurements(np.array([0.0, 1.0, 1.0, 2.0]), p, R, cov, np.array([0, 0, 1, 0]))
    P, _, near = interpolate_markers(meas, np.array([0.5, 1.0, 1.5]))
    np.testing.assert_allclose(P[:, 0], [0.5, 1.0, 1.5])
    np.testing.assert_allclose(near, [0.5, 0.0, 0.5])


def test_refine_rig_undoes_a_moved_camera(quick_session):
    """cam1's world pose knocked by 1 deg and 14 mm (a rig with a poor
    calibration): refine_extrinsics, against the IMU and cam0's fused
    trajectory, takes most of it back where the gripper works, and the
    smoother's error falls back near the unknocked one."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from agrumi.track import apply_extrinsics, refine_extrinsics

    s = load_session(quick_session)
    truth, cams = _truth(quick_session)
    inputs = load_track_inputs(quick_session)
    offsets = {"imu": {"time_offset_s": truth["time_offset_s"]}, "cameras": {c: {"clock_offset_s": o} for c, o in cams.items()}}
    knock = np.eye(4)
    knock[:3, :3] = Rotation.from_rotvec(np.radians(1.0) * np.array([0.6, 0.0, 0.8])).as_matrix()
    knock[:3, 3] = [0.01, 0.0, 0.01]
    knocked = replace(inputs, cameras=apply_extrinsics(inputs.cameras, {"cam1": {"T_correction": knock}}))
    corr = refine_extrinsics(knocked, offsets)
    assert set(corr) == {"cam1"}  # cam0 holds the world
    left = corr["cam1"]["T_correction"] @ knock  # identity if undone exactly
    centre = inputs.cameras["cam1"].p.mean(axis=0)  # where the gripper works
    moved = np.linalg.norm(left[:3, :3] @ centre + left[:3, 3] - centre)
    knocked_by = np.linalg.norm(knock[:3, :3] @ centre + knock[:3, 3] - centre)
    # measured: 28 mm knocked, 10 mm left; cam0 alone leaves the fused
    # trajectory to the IMU where it loses the gripper, and that limits the fit
    assert knocked_by > 0.012 and moved < knocked_by / 2, (moved, knocked_by)
    assert corr["cam1"]["rms_after_m"] < corr["cam1"]["rms_before_m"]
    e = {name: track_errors(s, track_with(x, offsets, "smoother"))[0] for name, x in
         (("true", inputs), ("knocked", knocked), ("refined", replace(knocked, cameras=apply_extrinsics(knocked.cameras, corr))))}
    # measured: 14.2 mm knocked, 3.1 mm refined, 1.8 mm with the true rig
    assert e["refined"] < e["knocked"] / 3 and e["refined"] < 2 * e["true"], e


def test_track_repose_a_camera_that_disagrees_with_the_rig(tmp_path, quick_session):
    """rig.json with cam1 2 cm and 1.5 deg off: agrumi track sees cam1's poses
    sit off the fused trajectory, re-poses it against the IMU and cam0 with a
    warning, and the trajectory's error falls back near the true rig's."""
    import shutil

    from scipy.spatial.transform import Rotation

    from agrumi.io import write_rig_json
    from agrumi.localize import run_localize

    dst = tmp_path / "s"
    shutil.copytree(quick_session, dst)
    base = track_errors(load_session(dst), run_track(dst))[0]  # on the copy: the shared session is read-only
    rig = read_rig_json(dst / "output/rig.json")
    knock = np.eye(4)
    knock[:3, :3] = Rotation.from_rotvec(np.radians(1.5) * np.array([0.0, 0.6, 0.8])).as_matrix()
    knock[:3, 3] = [0.02, 0.0, 0.0]
    write_rig_json(dst / "output/rig.json", {n: (knock @ T if n == "cam1" else T, off, {}) for n, (T, off) in rig.items()})
    run_localize(dst)
    r = run_track(dst)
    assert r.rig_corrections is not None and set(r.rig_corrections) == {"cam1"}, r.offsets["warnings"]
    assert any(w.startswith("cam1: its poses disagreed with the rig") for w in r.offsets["warnings"])
    assert (dst / "output/rig_refined.json").is_file()
    err = track_errors(load_session(dst), r)[0]
    # measured 4.3 mm against 2.0 with the true rig (20 mm / 1.5 deg knocked:
    # several centimetres where the gripper works before the re-pose)
    assert err < 2.5 * base + 0.001, (err, base)


def test_evaluate_takes_tracks_clock_offsets_while_they_are_current(tmp_path, quick_session, pristine_output, monkeypatch):
    """``evaluate`` fuses with the offsets ``track`` wrote instead of searching
    the clocks again; the trajectories are those of a fresh search, and a
    changed input makes the recorded offsets stale."""
    import agrumi.track as track
    from agrumi.evaluate import session_estimates

    s = load_session(copy_session(quick_session, pristine_output, tmp_path / "s"))
    rec = track.recorded_offsets(s)
    assert rec is not None
    offsets, max_gap = rec
    written = read_json(s.output / "time_offsets.json")
    assert offsets["imu"] == written["imu"] and offsets["cameras"] == written["cameras"] and max_gap == 0.1
    reused = session_estimates(s)
    monkeypatch.setattr(track, "recorded_offsets", lambda session: None)
    searched = session_estimates(s)
    assert list(reused) == list(searched)
    for m in reused:
        np.testing.assert_allclose(reused[m].p, searched[m].p, atol=1e-9, err_msg=m)
        np.testing.assert_allclose(reused[m].R, searched[m].R, atol=1e-9, err_msg=m)
    monkeypatch.undo()
    mp = s.output / "marker_poses.csv"
    mp.write_text(mp.read_text() + "\n")
    assert track.recorded_offsets(s) is None


def test_the_demos_track_loaded_its_kernels_from_the_warmed_cache(demo_result):
    """The demo compiles numba's kernels in a background process
    (``compiled.warm_up``) while the stages before track run; track and the
    rl method then load every kernel from the cache and compile none."""
    from agrumi.fusion import _eskf_forward, _preintegrate_pieces, _rts_backward
    from agrumi.fusion_rl import _rl_run

    for kernel in (_eskf_forward, _preintegrate_pieces, _rts_backward, _rl_run):
        assert sum(kernel.stats.cache_hits.values()) >= 1 and not kernel.stats.cache_misses, kernel
