"""The per-task trajectory verdict: its checks on made-up evidence, and on a
quick session (seed 1) whose clocks are right or made wrong."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from agrumi.io import read_json, read_rig_json
from agrumi.track import load_track_inputs, task_verdicts, timed_inputs, track_with
from agrumi.verdict import TaskEvidence, storage_in_world, task_verdict


def _twist(t: np.ndarray) -> np.ndarray:
    """A 7 rad/s roll peak at 3 s, about 0.3 s long."""
    return 7 * np.exp(-((t - 3.0) / 0.12) ** 2)


def _evidence(**changes) -> TaskEvidence:
    rng = np.random.default_rng(0)
    t = np.arange(0, 6, 1 / 60)
    lag = changes.pop("lag", 0.0)
    base = dict(t_frames=t, pos_std_m=np.full(len(t), 0.002), since_update_s=np.full(len(t), 0.02),
                pose_chi2=rng.chisquare(6, 150) / 6, pose_nis=rng.chisquare(6, 150) / 6,
                video_roll_rad_s=_twist(t) + rng.normal(0, 0.1, len(t)), traj_roll_rad_s=_twist(t - lag),
                storage_world_m=rng.normal(0, 0.002, (40, 3)))
    base.update(changes)
    return TaskEvidence(**base)


def test_consistent_evidence_is_ok_and_each_failure_is_named():
    """Chi-square residuals, full coverage and a still storage marker are ok;
    each broken check turns the verdict and says why."""
    center = np.zeros(3)
    v = task_verdict(_evidence(), [], center)
    assert v["verdict"] == "ok" and v["reasons"] == [], v
    assert 0.7 < v["figures"]["median_pose_chi2"] < 1.2 and abs(v["figures"]["video_lag_s"]) < 0.001
    assert abs(task_verdict(_evidence(lag=0.02), [], center)["figures"]["video_lag_s"] - 0.02) < 0.001
    t = np.arange(0, 6, 1 / 60)
    gap = np.where((t > 2) & (t < 4.5), t - 2, 0.02)  # 2.5 s without a pose
    cases = {
        "bad": [dict(since_update_s=gap), dict(pose_chi2=np.full(150, 20.0)), dict(pose_chi2=np.ones(5)),
                dict(storage_world_m=np.random.default_rng(1).normal(0, 0.1, (40, 3))),
                dict(lag=0.02), dict(lag=-0.03), dict(pos_std_m=np.full(len(t), 0.02))],
        "suspect": [dict(pose_chi2=np.full(150, 5.0)), dict(lag=0.006),
                    dict(since_update_s=np.where((t > 2) & (t < 3.5), t - 2, 0.02)),
                    # a third of the poses from a camera placed in the rig to +-10 mm
                    dict(rig_std_m=np.r_[np.zeros(100), np.full(50, 0.010)])],
    }
    # a camera placed to +-10 mm that gives a tenth of the poses, or one placed to +-2 mm, is fine
    for rs in (np.r_[np.zeros(135), np.full(15, 0.010)], np.full(150, 0.002)):
        v = task_verdict(_evidence(rig_std_m=rs), [], center)
        assert v["verdict"] == "ok", v
    for want, changes in cases.items():
        for ch in changes:
            v = task_verdict(_evidence(**ch), [], center)
            assert v["verdict"] == want and v["reasons"], (want, list(ch), v)
    # a clock warning makes every task at least suspect
    v = task_verdict(_evidence(), ["cam1: its clock is ambiguous"], center)
    assert v["verdict"] == "suspect" and v["reasons"][0].startswith("clock: cam1")


def test_storage_in_world_puts_the_marker_back_in_its_place():
    """A trajectory and the marker as the camera saw it from there: the
    marker's world position is the same at every sighting, NaN off the frames."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(2)
    t = np.arange(50) / 60
    R = Rotation.from_rotvec(rng.normal(0, 0.5, (50, 3))).as_matrix()
    p = rng.normal(0, 0.3, (50, 3))
    place = np.array([0.6, 0.2, -1.3])
    x = np.einsum("nji,nj->ni", R, place - p)  # the marker in each camera frame
    w = storage_in_world(t, p, R, np.r_[t[::5], 0.5 / 120], np.vstack([x[::5], x[:1]]))
    assert np.allclose(w[:-1], place) and np.isnan(w[-1]).all()


@pytest.fixture(scope="module")
def tracked(quick_session):
    inputs, offsets = timed_inputs(load_track_inputs(quick_session))
    return inputs, offsets


def test_a_right_session_is_trusted_and_a_wrong_clock_is_caught(tracked, quick_session):
    """With the estimated clocks no task of the quick session is bad; with the
    IMU's clock 40 ms off (the whole trajectory in the wrong place in time,
    which the cameras and the IMU still agree on) none is ok: the video's
    roll and the storage marker say so."""
    inputs, offsets = tracked
    good = task_verdicts(inputs, track_with(inputs, offsets, "smoother"))
    assert len(good["tasks"]) == len(read_json(quick_session / "output/segments.json")["tasks"])
    assert all(v["verdict"] != "bad" for v in good["tasks"]), good
    shifted = json.loads(json.dumps(offsets))
    shifted["imu"]["time_offset_s"] += 0.04
    for c in shifted["cameras"].values():
        if c.get("clock_offset_s") is not None:
            c["clock_offset_s"] -= 0.04  # the cameras keep their offset to the IMU
    bad = task_verdicts(inputs, track_with(inputs, shifted, "smoother"))
    assert all(v["verdict"] != "ok" for v in bad["tasks"]), bad
    lag_good = [v["figures"]["video_lag_s"] for v in good["tasks"]]
    lag_bad = [v["figures"]["video_lag_s"] for v in bad["tasks"]]
    # the trajectory shows each pose 40 ms early: the video's roll says so
    assert max(abs(x) for x in lag_good) < 0.004, lag_good
    assert all(abs(x + 0.04) < 0.005 for x in lag_bad), lag_bad
    assert all(v["verdict"] == "bad" for v in bad["tasks"]), bad


def test_export_drops_a_bad_task_with_its_reasons(tmp_path, quick_session):
    """A task marked bad in verdicts.json is not exported by default, and the
    report gives the verdict's reasons; --accept bad keeps it."""
    from agrumi.export import ExportOptions, session_episodes
    from agrumi.config import load_session

    dst = tmp_path / "s"
    shutil.copytree(quick_session, dst)
    v = read_json(dst / "output/verdicts.json")
    v["tasks"][0]["verdict"], v["tasks"][0]["reasons"] = "bad", ["made up for the test"]
    (dst / "output/verdicts.json").write_text(json.dumps(v))
    s = load_session(dst)
    eps, usage = session_episodes(s, ExportOptions())
    assert (0, "trajectory bad: made up for the test") in usage.dropped
    assert all(int(e.task["index"]) != 0 for e in eps)
    eps_all, usage_all = session_episodes(s, ExportOptions(accept_verdict="bad"))
    assert any(int(e.task["index"]) == 0 for e in eps_all) and not any(k == 0 for k, _ in usage_all.dropped)
    assert read_rig_json(dst / "output/rig.json")  # the session is otherwise untouched
