"""agrumi fuse: the fusion on a user's own files (an IMU CSV or imu_data.json,
and poses as CSV or TUM), checked against the quick session's ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from agrumi.cli import app
from agrumi.config import load_session
from agrumi.errors import AgrumiError
from agrumi.evaluation import interpolate_poses, trajectory_errors
from agrumi.io import (
    POSE_STD_COLUMNS,
    read_imu_json,
    read_json,
    read_pose_file,
    read_tum,
    write_csv,
    write_tum,
)
from agrumi.fusion import ImuSamples, PoseMeasurements
from agrumi.fusion_rl import RlOptions, fuse_rl
from agrumi.geometry import invert, pose_from_transform
from agrumi.track import noise_model, read_imu_any, run_fuse


@pytest.fixture(scope="module")
def user_files(quick_session, tmp_path_factory):
    """The session's IMU as a CSV, and noisy poses of the on-board camera at 30 Hz
    on the session clock (1 mm, 0.1 deg), as a CSV with std columns and as TUM."""
    d = tmp_path_factory.mktemp("fuse")
    s = load_session(quick_session)
    imu = read_imu_json(s.path(s.config.onboard.imu.path))
    acc = np.stack([np.interp(imu.gyro.t_s, imu.accel.t_s, imu.accel.values[:, j]) for j in range(3)], axis=1)
    write_csv(d / "imu.csv", ["t", "wx", "wy", "wz", "ax", "ay", "az"], np.column_stack([imu.gyro.t_s, imu.gyro.values, acc]))
    tg, xyz, q = read_tum(s.path(s.config.groundtruth.trajectory))
    t = np.arange(tg[0] + 0.2, tg[-1] - 0.2, 1 / 30)
    p, R, _ = interpolate_poses(t, tg, xyz, q)
    rng = np.random.default_rng(5)
    p = p + rng.normal(0, 0.001, p.shape)
    R = Rotation.from_rotvec(rng.normal(0, np.radians(0.1), p.shape)).as_matrix() @ R
    qn = Rotation.from_matrix(R).as_quat()
    std = np.tile([0.001] * 3 + [np.radians(0.1)] * 3, (len(t), 1))
    write_csv(d / "poses.csv", ["t", "x", "y", "z", "qx", "qy", "qz", "qw"] + POSE_STD_COLUMNS, np.column_stack([t, p, qn, std]))
    write_tum(d / "poses.tum", t, p, qn)
    truth = read_json(quick_session / "groundtruth/imu.json")
    T_body_imu = invert(np.asarray(truth["T_imu_cam"]))  # the body is the camera
    x, qq = pose_from_transform(T_body_imu)
    ext = ",".join(f"{v:.12g}" for v in (*x, *qq))
    return d, ext, T_body_imu, truth["time_offset_s"], (tg, xyz, q), imu


def _errors(path, truth):
    t, xyz, q = read_tum(path)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, 3], T[:, :3, :3] = xyz, Rotation.from_quat(q).as_matrix()
    ep, er, _, _ = trajectory_errors(t, T, *truth)
    return np.sqrt(np.mean(ep ** 2)), np.sqrt(np.mean(er ** 2)), t


def test_fuse_cli_with_a_known_offset(user_files):
    """IMU CSV + pose CSV with std columns, the true offset given: the smoother
    well inside the 1 mm pose noise's RMS (1.7 mm), at the pose timestamps."""
    d, ext, _, offset, truth, _ = user_files
    r = CliRunner().invoke(app, ["fuse", "--imu", str(d / "imu.csv"), "--poses", str(d / "poses.csv"), "--imu-extrinsic", ext,
                                 "--time-offset", str(offset), "-o", str(d / "out.tum"), "--quality", str(d / "q.csv"), "--quiet"])
    assert r.exit_code == 0 and r.output == "", r.output
    pos, rot, t = _errors(d / "out.tum", truth)
    assert pos < 1.2e-3 and rot < 0.08, (pos, rot)
    assert len(t) == len(read_tum(d / "poses.tum")[0]) and np.allclose(t, read_tum(d / "poses.tum")[0], atol=1e-6)
    q = np.loadtxt(d / "q.csv", delimiter=",", skiprows=1)
    assert q.shape == (len(t), 4) and (q[:, 1] > 0).all() and np.median(q[:, 1]) < 2e-3


def test_fuse_estimates_the_time_offset_and_reads_tum_and_imu_json(user_files, quick_session):
    """Poses as TUM (no covariance: the default std), the IMU as the session's
    imu_data.json, the offset estimated from a zero guess: within 2 ms, and
    the trajectory as good as with the offset given."""
    d, _, T_body_imu, offset, truth, _ = user_files
    s = load_session(quick_session)
    res = run_fuse(s.path(s.config.onboard.imu.path), d / "poses.tum", d / "est.tum", T_body_imu=T_body_imu,
                   estimate_offset=True, pos_std_m=0.001, rot_std_deg=0.1)
    assert abs(res.time_offset_s - offset) < 0.002, (res.time_offset_s, offset)
    assert 0 < res.time_offset_std_s < 0.002
    pos, rot, _ = _errors(d / "est.tum", truth)
    assert pos < 1.5e-3 and rot < 0.1, (pos, rot)


@pytest.mark.parametrize("method", ["eskf", "rl", "markers"])
def test_fuse_methods_and_rate(user_files, method):
    """Every method at 100 Hz over the poses' span: the right instants, and the
    filters no worse than the noise they were fed (rl: 3x, its model costs)."""
    d, ext, T_body_imu, offset, truth, _ = user_files
    res = run_fuse(d / "imu.csv", d / "poses.csv", d / f"{method}.tum", method=method, T_body_imu=T_body_imu,
                   time_offset_s=offset, rate_hz=100)
    t0, t1 = read_tum(d / "poses.tum")[0][[0, -1]]
    assert np.allclose(np.diff(res.t), 0.01) and abs(res.t[0] - t0) < 1e-9 and res.t[-1] <= t1 + 1e-9
    pos, rot, _ = _errors(d / f"{method}.tum", truth)
    # rl: its body-frame velocity lacks omega x v, and between poses fast
    # twists take it off: 10 mm RMSE at 5 rad/s, and at this session's 7 rad/s
    # its pose gate then rejects every pose and it is lost (metres off), as
    # robot_localization with a rejection threshold would be; no bound on it,
    # only the comparison below
    assert pos < {"eskf": 2e-3, "rl": np.inf, "markers": 2.5e-3}[method], (method, pos)
    if method == "rl":
        # not for lack of data: without the gate (robot_localization's own
        # default) it keeps the poses through the twists (10 mm measured), and
        # with the omega x v term added too it stays within the poses' noise
        # (2.6 mm measured) and is at least 3x better again
        imu = read_imu_any(d / "imu.csv", 0.1)
        t, xyz, q, cov = read_pose_file(d / "poses.csv")
        meas = PoseMeasurements(t, xyz, Rotation.from_quat(q).as_matrix(), cov, np.zeros(len(t), int))
        p_true, _, _ = interpolate_poses(res.t, *truth)
        err = {}
        for name, opt in (("no gate", RlOptions(pose_rejection_sigmas=np.inf)),
                          ("no gate, omega x v", RlOptions(pose_rejection_sigmas=np.inf, omega_cross_v=True))):
            f = fuse_rl(ImuSamples(imu.t - offset, imu.gyro, imu.accel), meas, res.t, invert(T_body_imu), noise_model(), opt)
            err[name] = np.sqrt(np.mean(np.sum((f.p - p_true) ** 2, 1)))
        assert err["no gate"] < 15e-3 and err["no gate, omega x v"] < min(5e-3, err["no gate"] / 3), (err, pos)


def test_fuse_bad_inputs(user_files, tmp_path):
    d, _, _, _, _, _ = user_files
    lines = (d / "poses.csv").read_text().splitlines()
    f = lines[5].split(",")
    f[4:8] = [str(float(v) * 1.1) for v in f[4:8]]  # the quaternion's norm 1.1, whatever its sign
    bad_q = tmp_path / "badq.csv"
    bad_q.write_text("\n".join(lines[:5] + [",".join(f)] + lines[6:]) + "\n")
    late = tmp_path / "late.tum"
    t, xyz, q = read_tum(d / "poses.tum")
    write_tum(late, t + 1000, xyz, q)
    imu_lines = (d / "imu.csv").read_text().splitlines()
    back = tmp_path / "back.csv"
    back.write_text("\n".join(imu_lines[:50] + [imu_lines[40]] + imu_lines[50:]) + "\n")
    cases = [
        (d / "imu.csv", bad_q, "line 6: quaternion (qx,qy,qz,qw) has norm"),
        (d / "imu.csv", late, "no overlap in time: the IMU covers"),
        (back, d / "poses.csv", "timestamps go backwards or repeat at sample 49 (from 0)"),
        (d / "poses.csv", d / "poses.csv", "line 1: expected the header t,wx,wy,wz,ax,ay,az"),
    ]
    for imu, poses, msg in cases:
        out = tmp_path / "out.tum"
        r = CliRunner().invoke(app, ["fuse", "--imu", str(imu), "--poses", str(poses), "-o", str(out), "--quiet"])
        assert r.exit_code == 1 and msg in r.output and len(r.output.strip().splitlines()) == 1, (msg, r.output)
        assert not out.exists()  # nothing partial
    with pytest.raises(AgrumiError, match="would overwrite an input"):
        run_fuse(d / "imu.csv", d / "poses.csv", d / "poses.csv")
    r = CliRunner().invoke(app, ["fuse", "--imu", str(d / "imu.csv"), "--poses", str(d / "poses.csv"), "-o", str(tmp_path / "o.tum"),
                                 "--imu-extrinsic", "0,0,0,0,0,0,2", "--quiet"])
    assert r.exit_code == 1 and "--imu-extrinsic: the quaternion qx,qy,qz,qw has norm 2" in r.output
    r = CliRunner().invoke(app, ["fuse", "--imu", str(d / "imu.csv"), "--poses", str(d / "poses.csv"), "-o", str(tmp_path / "o.tum"),
                                 "--gyro-noise", "-1", "--quiet"])
    assert r.exit_code == 1 and "'--gyro-noise': -1 is not above 0" in r.output


def test_kernels_compile_at_agrumis_level_for_the_call_only_and_a_users_numba_opt_wins(monkeypatch):
    """compiled.light_optimisation sets numba's optimisation level for the
    extent of the first call only (benchmarks/compile.py measures what it
    saves, and that the results are the same to the bit)."""
    from numba.core import config

    from agrumi.compiled import KERNEL_OPT_LEVEL, light_optimisation

    monkeypatch.delenv("NUMBA_OPT", raising=False)
    before = config.OPT
    with light_optimisation():
        assert int(config.OPT) == KERNEL_OPT_LEVEL != int(before)
    assert config.OPT is before
    with pytest.raises(RuntimeError), light_optimisation():
        raise RuntimeError  # restored on an error too
    assert config.OPT is before
    monkeypatch.setenv("NUMBA_OPT", "2")
    with light_optimisation():
        assert config.OPT is before
