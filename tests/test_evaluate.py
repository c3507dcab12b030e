"""agrumi evaluate and agrumi ape: the readers, alignment, time offsets, per-task
splitting, and agreement with evo (the standard tool; a test-only dependency,
it is GPL)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from builders import copy_session, write_motive_take

from agrumi.cli import app
from agrumi.errors import AgrumiError, FormatError
from agrumi.evaluate import Trajectory, compare, run_ape, run_evaluate, summary
from agrumi.evaluation import associate, estimate_offset
from agrumi.io import (
    read_euroc_groundtruth,
    read_json,
    read_motive_csv,
    read_trajectory,
    write_tum,
)


def _truth(n=1200, rate=100.0, seed=0):
    """A smooth 6-DoF trajectory with a quick twist every 3 s (as a picker's: the
    angular speed's sharp peaks are what make time observable)."""
    t = np.arange(n) / rate
    p = np.stack([0.4 * np.sin(0.7 * t), 0.3 * np.cos(0.5 * t), 0.1 * np.sin(1.3 * t)], 1)
    twist = 1.2 * np.exp(-(((t % 3.0) - 1.5) ** 2) / 0.02)
    rv = np.stack([0.6 * np.sin(0.9 * t), 0.4 * np.sin(1.7 * t + 1), 0.8 * np.sin(0.4 * t) ** 3 + twist], 1)
    return t, p, Rotation.from_rotvec(rv).as_matrix()


def _noisy(p, R, rng, pos=0.002, rot_deg=0.2):
    return p + rng.normal(0, pos, p.shape), Rotation.from_rotvec(rng.normal(0, np.radians(rot_deg), p.shape)).as_matrix() @ R


def test_known_rigid_transform_and_scale_are_removed():
    """An estimate in another frame (and, for sim3, another scale): se3 and sim3
    recover the noise level (2 mm per axis: 3.5 mm RMSE), none sees the offset."""
    rng = np.random.default_rng(1)
    t, p, R = _truth()
    G = Rotation.from_euler("xyz", [10, -20, 70], degrees=True).as_matrix()
    pn, Rn = _noisy(p, R, rng)
    ref = Trajectory(t, p, R)
    est = Trajectory(t, pn @ G.T + [1.0, 2.0, 0.5], G @ Rn)
    r = compare(ref, est, "se3")
    assert 0.0030 < r["stats_translation_m"]["rmse"] < 0.0040, r["stats_translation_m"]
    assert np.degrees(Rotation.from_matrix(r["alignment"]["R"] @ G).magnitude()) < 0.1
    assert r["stats_rotation_deg"]["rmse"] < 0.5
    assert compare(ref, est, "none")["stats_translation_m"]["rmse"] > 1.0
    scaled = Trajectory(t, 0.5 * (pn @ G.T) + [1.0, 2.0, 0.5], G @ Rn)
    r = compare(ref, scaled, "sim3")
    assert abs(r["alignment"]["scale"] - 2.0) < 0.01 and r["stats_translation_m"]["rmse"] < 0.004
    assert compare(ref, scaled, "se3")["stats_translation_m"]["rmse"] > 0.05  # se3 cannot fix a scale


def test_a_known_time_offset_is_recovered():
    """The estimate's clock 0.137 s behind: found from the angular speeds within
    1 ms; evaluated with it, the error is the noise again."""
    rng = np.random.default_rng(2)
    t, p, R = _truth(n=3000)
    pn, Rn = _noisy(p, R, rng, 0.001, 0.1)
    est = Trajectory(t - 0.137, pn, Rn)  # est time + 0.137 = reference time
    o = estimate_offset(t, R, est.t, est.R)
    assert abs(o - 0.137) < 1e-3, o
    r = compare(Trajectory(t, p, R), est, "none", offset=o)
    assert r["stats_translation_m"]["rmse"] < 0.003
    assert compare(Trajectory(t, p, R), est, "none", max_diff=0.2)["stats_translation_m"]["rmse"] > 0.01


def test_association_follows_evo():
    """Each pose of the shorter trajectory takes the nearest of the longer one
    within max_diff; poses further away are dropped."""
    t_ref = np.arange(0, 10, 0.01)
    t_est = np.array([0.004, 0.5, 0.5051, 3.333, 9.995, 12.0])
    i, j = associate(t_ref, t_est, 0.01)
    assert j.tolist() == [0, 1, 2, 3, 4] and np.allclose(t_ref[i], [0.0, 0.5, 0.51, 3.33, 9.99])
    i, j = associate(t_ref, t_est, 0.0035)  # 0.003 s off is kept, 0.004 s dropped
    assert j.tolist() == [1, 3]


def test_per_task_numbers_match_a_direct_computation(demo_result):
    """evaluate's per-task ATE equals the errors of the poses inside each task's
    span computed directly; the session row pools every task; the smoother's
    errors are (but for the lost frames) the ones track_errors reports."""
    root = demo_result.session
    res = run_evaluate(root)
    ev = read_json(root / "output/evaluation.json")
    assert set(ev["methods"]) == {"smoother", "eskf", "rl", "markers"}
    assert all((root / "output/figures" / f).stat().st_size > 10_000 for f in ("trajectories.png", "errors.png"))
    tasks = read_json(root / "output/segments.json")["tasks"]
    s = res.series["smoother"]
    for k, task in enumerate(tasks):
        m = (s["t"] >= task["start_time"]) & (s["t"] <= task["end_time"])
        direct = s["translation_m"][m]
        got = ev["methods"]["smoother"]["tasks"][k]["translation_m"]
        assert got["n"] == m.sum() > 100
        assert np.isclose(got["rmse"], np.sqrt(np.mean(direct ** 2))) and np.isclose(got["max"], direct.max())
        assert np.isclose(got["median"], np.median(direct))
    # the same errors as the demo's, but for the lost frames outside the marker poses' span, which evaluate leaves out
    assert np.isclose(ev["methods"]["smoother"]["session"]["translation_m"]["rmse"], demo_result.track_errors["smoother"][0], rtol=0.01)
    assert summary(s, np.zeros(len(s["t"]), bool)) == {"n": 0}
    # the task samples the smoother follows within 1 cm RMSE; rl's worst task is worse than the smoother's worst
    rows = ev["methods"]
    assert max(t["translation_m"]["rmse"] for t in rows["smoother"]["tasks"]) < 0.010
    assert max(t["translation_m"]["rmse"] for t in rows["rl"]["tasks"]) > max(t["translation_m"]["rmse"] for t in rows["smoother"]["tasks"])


def test_evaluate_reads_orbslam_and_other_estimates(quick_session, pristine_output, tmp_path):
    """An ORB-SLAM3 camera_trajectory.csv in its own frame and clock (shifted by
    0.25 s, lost rows included) is aligned, its offset estimated, and scored
    like the smoother it was made from; an extra TUM estimate too."""
    from agrumi.io import read_tum, write_umi_camera_trajectory

    root = copy_session(quick_session, pristine_output, tmp_path / "s")  # evaluate writes: on a copy
    t, xyz, q = read_tum(root / "output/trajectory.tum")
    G = Rotation.from_euler("z", 40, degrees=True)
    lost = np.zeros(len(t), bool)
    lost[:30] = True
    csv = tmp_path / "camera_trajectory.csv"
    write_umi_camera_trajectory(csv, t - 0.25, G.apply(xyz) + [3, 0, 0], (G * Rotation.from_quat(q)).as_quat(), lost)
    r = CliRunner().invoke(app, ["evaluate", str(root), "--orbslam", str(csv), "--estimate-orbslam-offset",
                                 "--estimate", f"copy={root / 'output/trajectory.tum'}", "--quiet"])
    assert r.exit_code == 0, r.output
    ev = read_json(root / "output/evaluation.json")
    o = ev["methods"]["orbslam3"]
    # against the ground truth the smoother itself runs a few ms late (its IMU clock offset is ~5 ms off
    # on the quick preset), so the copy's offset is 0.25 s plus that
    gt, sm = (Trajectory.from_quat(*read_trajectory(f)) for f in (s_gt(root), root / "output/trajectory.tum"))
    own = estimate_offset(gt.t, gt.R, sm.t, sm.R)
    assert abs(o["offset_s"] - (0.25 + own)) < 1e-3 and abs(own) < 0.01 and o["alignment"] == "se3", (o["offset_s"], own)
    sm = ev["methods"]["smoother"]["session"]["translation_m"]["rmse"]
    assert o["session"]["translation_m"]["rmse"] < sm * 1.2 + 1e-3
    assert o["session"]["translation_m"]["n"] < ev["methods"]["copy"]["session"]["translation_m"]["n"]  # lost rows left out


def s_gt(root):
    from agrumi.config import load_session

    s = load_session(root)
    return s.path(s.config.groundtruth.trajectory)


def _evo_ape(ref_path, est_path, align: str):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(ref_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    if align != "none":
        est.align(ref, correct_scale=align == "sim3")
    out = {}
    for key, rel in (("translation_m", metrics.PoseRelation.translation_part), ("rotation_deg", metrics.PoseRelation.rotation_angle_deg)):
        m = metrics.APE(rel)
        m.process_data((ref, est))
        out[key] = m.get_all_statistics()
    return out


def _assert_agrees(ours: dict, evo: dict) -> None:
    for key in ("translation_m", "rotation_deg"):
        for stat in ("rmse", "mean", "median", "std", "min", "max"):
            assert abs(ours[key][stat] - evo[key][stat]) < 1e-6, (key, stat, ours[key][stat], evo[key][stat])


def test_ape_agrees_with_evo_on_the_real_tum_pair(shared_data, tmp_path):
    """freiburg1_xyz ground truth against RGBD-SLAM, SE(3): evo's 0.013470 m RMSE
    (../shared/README.md), and every statistic to 1e-6."""
    ref, est = shared_data / "traj/freiburg1_xyz-groundtruth.txt", shared_data / "traj/freiburg1_xyz-rgbdslam.txt"
    r = run_ape(ref, est, json_path=tmp_path / "ape.json")
    assert abs(r["translation_m"]["rmse"] - 0.013470) < 5e-7 and r["matched"] == 785
    _assert_agrees(r, _evo_ape(ref, est, "se3"))
    assert read_json(tmp_path / "ape.json")["translation_m"]["rmse"] == r["translation_m"]["rmse"]


@pytest.mark.parametrize("align", ["se3", "sim3", "none"])
def test_ape_agrees_with_evo_on_synthetic_files(tmp_path, align):
    """Irregular timestamps, a rigid transform and a scale: every statistic to 1e-6."""
    rng = np.random.default_rng(7)
    t, p, R = _truth(n=900, rate=30.0)
    te = np.sort(t + rng.uniform(-0.004, 0.004, len(t)))[::2]
    pe, Re = _noisy(np.array([np.interp(te, t, p[:, k]) for k in range(3)]).T, R[::2], rng, 0.01, 1.0)
    G = Rotation.from_euler("xyz", [5, 50, -30], degrees=True)
    write_tum(tmp_path / "ref.tum", t, p, Rotation.from_matrix(R).as_quat())
    write_tum(tmp_path / "est.tum", te, 0.8 * G.apply(pe) + [0.3, -1, 2], (G * Rotation.from_matrix(Re)).as_quat())
    r = run_ape(tmp_path / "ref.tum", tmp_path / "est.tum", alignment=align)
    _assert_agrees(r, _evo_ape(tmp_path / "ref.tum", tmp_path / "est.tum", align))


def test_euroc_and_motive_readers(tmp_path):
    t, p, R = _truth(n=50)
    q = Rotation.from_matrix(R).as_quat()
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z [],v_RS_R_x [m s^-1]"]
    lines += [f"{1403636579758555392 + int(round(tt * 1e9))},{x},{y},{z},{qw},{qx},{qy},{qz},0.0"
              for tt, (x, y, z), (qx, qy, qz, qw) in zip(t, p, q)]
    (tmp_path / "gt.csv").write_text("\n".join(lines) + "\n")
    te, pe, qe = read_euroc_groundtruth(tmp_path / "gt.csv")
    assert np.allclose(te - te[0], t, atol=1e-6) and np.allclose(pe, p) and np.allclose(qe, q)
    (tmp_path / "bad.csv").write_text("\n".join(lines[:4] + ["1403636579758555392,0.1,zz,0,1,0,0,0"]) + "\n")
    with pytest.raises(FormatError, match="line 5: not a number"):
        read_euroc_groundtruth(tmp_path / "bad.csv")

    write_motive_take(tmp_path / "take.csv", t, p, q, untracked=7)
    m = read_motive_csv(tmp_path / "take.csv")
    keep = np.arange(len(t)) != 7  # frame 7 was not tracked
    assert m.body == "gripper" and m.frame_rate_hz == 100.0 and m.start_time.startswith("2026-06-01")
    assert np.allclose(m.t, t[keep], atol=1e-6) and np.allclose(m.xyz, p[keep]) and np.allclose(m.quat_xyzw, q[keep])
    assert np.allclose(read_trajectory(tmp_path / "take.csv", "motive")[1], p[keep])
    with pytest.raises(FormatError, match="no rigid body 'cube'; the file has gripper"):
        read_motive_csv(tmp_path / "take.csv", "cube")
    rows = (tmp_path / "take.csv").read_text().splitlines()
    (tmp_path / "euler.csv").write_text("\n".join([rows[0].replace("Quaternion", "XYZ")] + rows[1:]) + "\n")
    with pytest.raises(FormatError, match="'Rotation Type' is 'XYZ'"):
        read_motive_csv(tmp_path / "euler.csv")


def test_evaluate_and_ape_bad_input(tmp_path, demo_result):
    import shutil

    from agrumi.config import load_session

    s = load_session(demo_result.session)
    shutil.copytree(demo_result.session, tmp_path / "s", ignore=shutil.ignore_patterns("segments.json", "*.mp4"))
    for v in demo_result.session.rglob("*.mp4"):  # the videos by link: only segments.json is missing
        (tmp_path / "s" / v.relative_to(demo_result.session)).symlink_to(v)
    with pytest.raises(AgrumiError, match="segments.json: no task samples"):
        run_evaluate(tmp_path / "s")
    (tmp_path / "x.tum").write_text("1 2 3\n")
    r = CliRunner().invoke(app, ["ape", str(tmp_path / "x.tum"), str(s.path(s.config.groundtruth.trajectory)), "--quiet"])
    assert r.exit_code == 1 and "x.tum: line 1: expected 8 values" in r.output
    far = tmp_path / "far.tum"
    t, xyz, q = read_trajectory(s.path(s.config.groundtruth.trajectory))
    write_tum(far, t + 100, xyz, q)
    r = CliRunner().invoke(app, ["ape", str(s.path(s.config.groundtruth.trajectory)), str(far), "--quiet"])
    assert r.exit_code == 1 and "poses of the estimate match the reference in time" in r.output


def test_hand_eye_is_recovered():
    """Mocap poses of the gripper's rigid body and camera poses in another world:
    the camera's pose in the body (AX = XB) within 1 mm and 0.1 deg."""
    from agrumi.evaluation import estimate_hand_eye

    rng = np.random.default_rng(4)
    t, p, R = _truth(n=1500)
    X = np.eye(4)
    X[:3, :3] = Rotation.from_euler("xyz", [90, 5, -30], degrees=True).as_matrix()
    X[:3, 3] = [0.02, -0.08, 0.11]
    W = np.eye(4)
    W[:3, :3] = Rotation.from_euler("z", 77, degrees=True).as_matrix()
    W[:3, 3] = [1.0, -2.0, 0.3]
    B = np.tile(np.eye(4), (len(t), 1, 1))
    B[:, :3, :3], B[:, :3, 3] = R, p
    C = W @ B @ X
    pc, Rc = _noisy(C[:, :3, 3], C[:, :3, :3], rng, 0.0003, 0.02)
    T = estimate_hand_eye(p, R, pc, Rc)
    assert np.linalg.norm(T[:3, 3] - X[:3, 3]) < 1e-3
    assert np.degrees(Rotation.from_matrix(T[:3, :3] @ X[:3, :3].T).magnitude()) < 0.1


def test_evaluate_against_mocap_of_a_rigid_body(quick_session, pristine_output, tmp_path):
    """A mocap file of markers 12 cm off the camera (Motive-like: the rigid
    body's pose, not the camera's): with the hand-eye given, evaluate gives the
    ground truth's numbers; estimated, it finds the offset within 1 cm and 1 deg."""
    from agrumi.io import read_tum

    root = copy_session(quick_session, pristine_output, tmp_path / "s")
    t, xyz, q = read_tum(s_gt(root))
    X = np.eye(4)
    X[:3, :3] = Rotation.from_euler("xyz", [0, 20, 90], degrees=True).as_matrix()
    X[:3, 3] = [0.0, -0.12, 0.03]
    C = np.tile(np.eye(4), (len(t), 1, 1))
    C[:, :3, :3], C[:, :3, 3] = Rotation.from_quat(q).as_matrix(), xyz
    B = C @ np.linalg.inv(X)
    write_tum(tmp_path / "mocap.tum", t, B[:, :3, 3], Rotation.from_matrix(B[:, :3, :3]).as_quat())
    base = run_evaluate(root).methods["smoother"]["session"]["translation_m"]["rmse"]
    x = ",".join(f"{v:.12g}" for v in (*X[:3, 3], *Rotation.from_matrix(X[:3, :3]).as_quat()))
    r = CliRunner().invoke(app, ["evaluate", str(root), "--gt", str(tmp_path / "mocap.tum"), "--hand-eye", x, "--quiet"])
    assert r.exit_code == 0, r.output
    ev = read_json(root / "output/evaluation.json")
    assert abs(ev["methods"]["smoother"]["session"]["translation_m"]["rmse"] - base) < 1e-6
    res = run_evaluate(root, gt=tmp_path / "mocap.tum", T_body_cam="estimate")
    T = np.asarray(read_json(root / "output/evaluation.json")["hand_eye"]["T_body_cam"])
    # 7.5 mm on seed 1 since issue 15's changes to the rig and the poses (it was
    # under 5 mm): the estimate can only be as good as the trajectory it is fitted to
    assert np.linalg.norm(T[:3, 3] - X[:3, 3]) < 0.01
    assert np.degrees(Rotation.from_matrix(T[:3, :3] @ X[:3, :3].T).magnitude()) < 1.0
    # the estimated hand-eye costs up to 7.5 mm on this session now (see above)
    assert res.methods["smoother"]["session"]["translation_m"]["rmse"] < base + 0.008


def test_interpolated_association(tmp_path):
    """An estimate sampled between the reference's poses: nearest association
    pays the motion over half a sample, interpolation does not."""
    t, p, R = _truth(n=600, rate=50.0)
    write_tum(tmp_path / "ref.tum", t, p, Rotation.from_matrix(R).as_quat())
    tm = t[:-1] + 0.009  # 9 ms after each reference pose
    pm = np.array([np.interp(tm, t, p[:, k]) for k in range(3)]).T
    from scipy.spatial.transform import Slerp

    write_tum(tmp_path / "est.tum", tm, pm, Slerp(t, Rotation.from_matrix(R))(tm).as_quat())
    near = run_ape(tmp_path / "ref.tum", tmp_path / "est.tum", alignment="none")
    interp = run_ape(tmp_path / "ref.tum", tmp_path / "est.tum", alignment="none", sync="interpolate")
    assert interp["translation_m"]["rmse"] < 1e-5 < near["translation_m"]["rmse"]
    assert interp["matched"] == near["matched"] == len(tm)
    with pytest.raises(AgrumiError, match="--sync: 'cubic'"):
        run_ape(tmp_path / "ref.tum", tmp_path / "est.tum", sync="cubic")


def test_evaluate_without_any_trajectory_names_every_way_to_one(quick_session, pristine_output, tmp_path):
    """Segmented but not localized or tracked, and no ORB-SLAM3 run: one line
    that says what would give a trajectory, agrumi slam included (a session
    with no external cameras can still compare ORB-SLAM3; tests/test_slam.py)."""
    from agrumi.errors import InputError
    from agrumi.evaluate import run_evaluate

    root = copy_session(quick_session, pristine_output, tmp_path / "s", drop=("localize", "track", "evaluate"))
    assert (root / "output" / "segments.json").is_file() and not (root / "output" / "trajectory.tum").exists()
    with pytest.raises(InputError, match=r"no trajectory \(run 'agrumi localize' and 'agrumi track' first, or 'agrumi slam'"):
        run_evaluate(root)
    assert not (root / "output" / "evaluation.json").exists()


@pytest.mark.parametrize("tracked_by_agrumi", [True, False])
def test_an_orbslam3_run_that_tracked_nothing_is_in_the_comparison_at_0_percent(quick_session, pristine_output, tmp_path,
                                                                                 tracked_by_agrumi):
    """ORB-SLAM3 lost every frame (it does on some sessions: docs/benchmarks.md):
    a result of the comparison, shown per task at 0 %, not left out of it; with
    no track either, the evaluation is that result alone, not an error."""
    from agrumi.evaluate import markdown_table, run_evaluate
    from agrumi.io import read_tum, write_json, write_umi_camera_trajectory

    drop = () if tracked_by_agrumi else ("localize", "track", "evaluate")
    root = copy_session(quick_session, pristine_output, tmp_path / "s", drop=drop)
    t, xyz, q = read_tum(root / "groundtruth" / "trajectory.tum")
    d = root / "output" / "slam-mono"
    d.mkdir()
    lost = np.ones(len(t), bool)
    lost[[5, 9]] = False  # two frames: too few to align
    write_umi_camera_trajectory(d / "camera_trajectory.csv", t, xyz, q, lost)
    write_json(d / "slam.json", {"mode": "mono"})
    e = run_evaluate(root)
    m = e.methods["orbslam3-mono"]
    assert m["session"] == {"n": 0} and len(m["tasks"]) == len(e.tasks) >= 2
    fractions = [float((~lost[(t >= k["start_time"]) & (t <= k["end_time"])]).mean()) for k in e.tasks]
    assert [s["tracked_fraction"] for s in m["tasks"]] == pytest.approx(fractions)
    assert 0 < fractions[0] < 0.01 and fractions[1] == 0
    assert all(s["task_aligned_sim3"] == {"n": 0} and s["task_aligned_se3"] == {"n": 0} for s in m["tasks"])
    assert ("smoother" in e.methods) == tracked_by_agrumi
    table = markdown_table(e)
    for task, f in zip(e.tasks, fractions):
        assert f"| orbslam3-mono | {task['index']} | {f:.0%} | - | - | - | - |" in table
    saved = json.loads((root / "output" / "evaluation.json").read_text())
    assert saved["methods"]["orbslam3-mono"]["tasks"][1]["tracked_fraction"] == 0.0
    assert (root / "output" / "figures" / "errors.png").stat().st_size > 0
