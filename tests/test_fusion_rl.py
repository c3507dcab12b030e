"""The robot_localization reimplementation (``rl``): its model, its gate, and
what it achieves on exact data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agrumi.fusion import ImuSamples, NoiseModel, PoseMeasurements, fuse
from agrumi.fusion_rl import (
    euler_rate_matrix,
    fuse_rl,
    rl_correct,
    rl_transfer,
    rot_of,
    rpy_of,
)


#: numba's fusion kernels: after the demo fixture has compiled them (tests/conftest.py)
pytestmark = pytest.mark.compiled


def test_jacobian_is_the_derivative_of_the_transfer_function():
    """ekf.cpp's hand-written partial derivatives, checked numerically at a
    random state away from the pitch singularity."""
    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.6, 15)
    dt = 0.02
    for option in (False, True):  # and with the omega x v term added
        F, J = rl_transfer(x, dt, option)
        num = np.zeros((15, 15))
        for j in range(15):
            h = np.zeros(15)
            h[j] = 1e-6
            num[:, j] = (rl_transfer(x + h, dt, option)[0] @ (x + h) - rl_transfer(x - h, dt, option)[0] @ (x - h)) / 2e-6
        assert np.abs(J - num).max() < 1e-7
    # and the position moves by the body velocity rotated into the world
    assert np.allclose((F @ x)[0:3] - x[0:3], rot_of(x[3:6]) @ (x[6:9] * dt + 0.5 * x[12:15] * dt * dt))


def test_rpy_and_euler_rates_follow_tf2():
    """R = Rz(yaw) Ry(pitch) Rx(roll), and E maps Euler rates to world angular velocity."""
    rpy = np.array([0.3, -0.4, 1.1])
    R = rot_of(rpy)
    assert np.allclose(R, Rotation.from_euler("z", 1.1).as_matrix() @ Rotation.from_euler("y", -0.4).as_matrix()
                       @ Rotation.from_euler("x", 0.3).as_matrix())
    assert np.allclose(rpy_of(R), rpy)
    d = np.array([1e-6, -2e-6, 3e-6])
    w = Rotation.from_matrix(rot_of(rpy + d) @ R.T).as_rotvec()
    assert np.allclose(w, euler_rate_matrix(rpy) @ d, atol=1e-11)


def test_mahalanobis_gate_is_in_sigmas_whatever_the_dimension():
    """checkMahalanobisThreshold: a 3-dim innovation at a squared distance of 9
    (3 sigmas on one axis) passes a 3.1-sigma gate and fails a 2.9-sigma one."""
    P = np.eye(15) * 1e-9
    P[0:3, 0:3] = np.eye(3) * 0.5
    z = np.array([3.0, 0.0, 0.0])  # S = 0.5 + 0.5 = 1 on each axis
    for sigmas, ok in ((3.1, True), (2.9, False)):
        x, P1, accepted = rl_correct(np.zeros(15), P, np.arange(0, 3), z, np.eye(3) * 0.5, sigmas)
        assert accepted is ok
        assert np.isclose(x[0], 1.5 if ok else 0.0) and np.isclose(P1[0, 0], 0.25 if ok else 0.5)
    # the angle innovation is wrapped: yaw 3.1 measured against a state at -3.1 is 0.083 rad off, not 6.2
    x = np.zeros(15)
    x[5] = -3.1
    xn, _, accepted = rl_correct(x, np.eye(15), np.array([5]), np.array([3.1]), np.eye(1), 1.0)
    expected = -3.1 - (2 * np.pi - 6.2) / 2  # half of the 0.083 rad, the other way round the circle
    assert accepted and abs((xn[5] - expected + np.pi) % (2 * np.pi) - np.pi) < 1e-9 and -np.pi <= xn[5] <= np.pi


def _synthetic(speed: float):
    """Exact IMU (200 Hz) and exact poses (30 Hz) of a smooth hand-like motion
    in a level world, ``speed`` times the base pace."""

    def pose(t):
        s = speed * t
        p = np.stack([0.2 * np.sin(s), 0.1 * np.cos(1.3 * s), 0.05 * np.sin(0.7 * s)], 1)
        R = Rotation.from_rotvec(np.stack([0.3 * np.sin(0.5 * s), 0.2 * np.sin(0.9 * s), 0.4 * np.sin(0.3 * s)], 1)).as_matrix()
        return p, R

    ti = np.arange(0, 20, 1 / 200)
    _, Rm = pose(ti - 1e-4)
    p0, R0 = pose(ti)
    _, Rp = pose(ti + 1e-4)
    w = Rotation.from_matrix(np.swapaxes(Rm, 1, 2) @ Rp).as_rotvec() / 2e-4
    a = (pose(ti + 2e-3)[0] - 2 * p0 + pose(ti - 2e-3)[0]) / 4e-6
    f = np.einsum("nji,nj->ni", R0, a - [0, 0, -9.80665])
    tm = np.arange(0.01, 19.9, 1 / 30)
    pm, Rm = pose(tm)
    meas = PoseMeasurements(tm, pm, Rm, np.tile(np.eye(6) * 1e-6, (len(tm), 1, 1)), np.zeros(len(tm), int))
    tq = np.arange(0.5, 19.5, 1 / 60)
    return ImuSamples(ti, w, f), meas, tq, pose(tq)[0]


def test_rl_tracks_exact_data_but_its_model_costs_at_speed():
    """On exact data rl stays within 2 mm at a slow pace; at three times the
    pace its first-order Euler-angle model (body velocity without omega x v,
    which alone accounts for about a third of it) costs it 2.5x more, where
    the ESKF stays under 0.1 mm at both."""
    noise = NoiseModel(1e-3, 1e-2, 1e-5, 1e-4)
    errs = {}
    for speed in (1.0, 3.0):
        imu, meas, tq, p_true = _synthetic(speed)
        rl = fuse_rl(imu, meas, tq, np.eye(4), noise)
        ek = fuse(imu, meas, tq, np.eye(4), noise)
        errs[speed] = (np.sqrt(np.mean(np.sum((rl.p - p_true) ** 2, 1))), np.sqrt(np.mean(np.sum((ek.p - p_true) ** 2, 1))))
        assert rl.rejected == 0 and rl.accepted == len(meas.t)
        assert errs[speed][1] < 1e-4, errs
    assert errs[1.0][0] < 2e-3, errs
    assert errs[3.0][0] > 2.5 * errs[1.0][0], errs
