"""Camera models: round trips, agreement with OpenCV, UMI's resolution scaling."""

import cv2
import numpy as np
import pytest

from agrumi.camera import UMI_GOPRO_2_7K, FisheyeCamera, PinholeCamera
from agrumi.io import read_openicc_intrinsics


def test_fisheye_round_trip_over_the_whole_image_circle():
    """Every pixel inside the image circle unprojects to a ray that projects back to it, past 90 deg too."""
    cam = UMI_GOPRO_2_7K
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, cam.width, 20000), rng.uniform(0, cam.height, 20000)], 1)
    rays, valid = cam.unproject(uv)
    assert valid.mean() > 0.5
    back, ok = cam.project(rays[valid])
    assert ok.all()
    np.testing.assert_allclose(back, uv[valid], atol=1e-6)
    theta = np.degrees(np.arccos(rays[valid][:, 2]))
    assert theta.max() > 95.0  # the image circle reaches behind the lens plane


def test_fisheye_matches_opencv_in_front_of_the_lens():
    """Inside 90 deg the bearing model is cv2.fisheye's model exactly."""
    cam = UMI_GOPRO_2_7K
    rng = np.random.default_rng(1)
    p = rng.normal(size=(500, 3))
    p[:, 2] = np.abs(p[:, 2]) + 0.05
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
    np.testing.assert_allclose(cam.project(p)[0], ref.reshape(-1, 2), atol=1e-6)


def test_opencv_undistort_points_fails_beyond_90_degrees_but_ours_does_not():
    """Why the bearing formulation exists: cv2.fisheye.undistortPoints is wrong past 90 deg."""
    cam = UMI_GOPRO_2_7K
    theta = np.radians(97.0)
    ray = np.array([[np.sin(theta), 0.0, np.cos(theta)]])
    uv, ok = cam.project(ray)
    assert ok[0] and 1063 < np.hypot(*(uv[0] - [cam.cx, cam.cy])) < 1100
    back, _ = cam.unproject(uv)
    assert np.degrees(np.arccos(np.clip(back[0] @ ray[0], -1, 1))) < 1e-6
    xy = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.D).reshape(2)
    cv_ray = np.array([xy[0], xy[1], 1.0]) / np.linalg.norm([xy[0], xy[1], 1.0])
    assert np.degrees(np.arccos(np.clip(cv_ray @ ray[0], -1, 1))) > 5.0


def test_umi_scaling_to_960x720_gives_the_orbslam_focal_length():
    """UMI's convert_fisheye_intrinsics_resolution: f scales with the height (UMI's
    ORB-SLAM3 setting for 960x720 has fx = fy = 282.906909765)."""
    s = UMI_GOPRO_2_7K.scaled(960, 720)
    assert s.fx == pytest.approx(282.906909765, abs=1e-8)
    assert s.fy == s.fx
    assert s.cx == pytest.approx((1354.4265245977356 - 1352) * 720 / 2028 + 480)
    assert s.cy == pytest.approx(1011.4847310011687 * 720 / 2028)
    assert s.k == UMI_GOPRO_2_7K.k


def test_real_openicc_file_reads_as_the_shipped_defaults(shared_data):
    """../shared/data/umi/gopro_intrinsics_2_7k.json is accepted as is, fx = fy = focal_length."""
    cam = read_openicc_intrinsics(shared_data / "umi/gopro_intrinsics_2_7k.json")
    assert (cam.width, cam.height) == (2704, 2028)
    assert cam == UMI_GOPRO_2_7K


def test_monotonic_limit_of_the_umi_lens():
    """The KB polynomial of UMI's lens folds back at about 104 deg (r ~ 1103 px at 2.7K)."""
    c = FisheyeCamera(2704, 2028, 796.85, 796.85, 1352, 1014, UMI_GOPRO_2_7K.k, theta_max=np.pi)
    assert np.degrees(c.theta_max) == pytest.approx(104.0, abs=0.3)


def test_pinhole_matches_opencv_and_round_trips():
    """Pinhole projection is cv2.projectPoints; unprojection inverts it."""
    cam = PinholeCamera(1280, 720, 700.0, 701.0, 645.0, 355.0, (-0.1, 0.03, 4e-4, -3e-4, 0.002))
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(-0.8, 0.8, 300), rng.uniform(-0.45, 0.45, 300), np.ones(300)]) * rng.uniform(0.5, 3, (300, 1))
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.D)
    uv, ok = cam.project(p)
    assert ok.all()
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    rays = cam.unproject(uv)
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-9)
