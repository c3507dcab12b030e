"""The conventions of docs/conventions.md, pinned."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agrumi.config import load_session
from agrumi.io import read_csv
from agrumi.geometry import invert, look_at, pose_from_transform, transform_from_pose
from agrumi.markers import aruco_detector, aruco_object_corners, detect_aruco
from agrumi.sim.scene import finger_marker_poses
from agrumi.video import VideoReader


def test_quaternions_are_xyzw_and_active():
    """90 deg about z is (0, 0, sin 45, cos 45) and turns x into y."""
    T = transform_from_pose(np.zeros(3), np.array([0, 0, np.sqrt(0.5), np.sqrt(0.5)]))
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    t, q = pose_from_transform(T)
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_T_a_b_maps_b_coordinates_into_a():
    """T_a_c = T_a_b @ T_b_c, and invert gives T_b_a."""
    rng = np.random.default_rng(0)
    T_ab = transform_from_pose(rng.normal(size=3), Rotation.random(random_state=1).as_quat())
    T_bc = transform_from_pose(rng.normal(size=3), Rotation.random(random_state=2).as_quat())
    p_c = rng.normal(size=3)
    p_a = (T_ab @ T_bc @ np.append(p_c, 1))[:3]
    np.testing.assert_allclose((invert(T_ab @ T_bc) @ np.append(p_a, 1))[:3], p_c, atol=1e-12)


def test_camera_frames_are_opencv_optical():
    """x right, y down, z forward: a camera looking along +y with z up has x = +x, y = -z."""
    T = look_at(np.zeros(3), np.array([0, 1.0, 0]), np.array([0, 0, 1.0]))
    np.testing.assert_allclose(T[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)


def test_finger_markers_render_at_their_true_pose_in_opencvs_marker_frame(quick_session):
    """Detected finger-marker corners, unprojected through the session's fisheye
    model and solved with IPPE_SQUARE in OpenCV's marker frame, give the simulator's
    true marker pose: the renderer, the fisheye model, UMI's scaling and the
    marker frame all agree."""
    s = load_session(quick_session)
    width = read_csv(quick_session / "groundtruth/gripper_width.csv", ["t", "width_m"])["width_m"]
    det = aruco_detector("DICT_4X4_50")
    with VideoReader(quick_session / s.config.onboard.video) as r:
        cam = s.onboard_camera(r.width, r.height)
        for i, f in enumerate(r.frames()):
            if i == 30:
                break
    found = detect_aruco(det, cv2.cvtColor(f, cv2.COLOR_RGB2GRAY))
    for mid, T_true in zip((0, 1), finger_marker_poses(width[30])):
        rays, ok = cam.unproject(found[mid])
        assert ok.all()
        _, rvec, tvec = cv2.solvePnP(aruco_object_corners(0.016), rays[:, :2] / rays[:, 2:], np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        # a frame convention gone wrong is centimetres off; corner noise under
        # the session's haze is up to ~2 mm at 7 cm
        assert np.linalg.norm(tvec.ravel() - T_true[:3, 3]) < 0.003
        assert tvec.ravel()[2] == pytest.approx(s.config.gripper.finger_nominal_depth_m, abs=0.002)
        # A 16 mm marker spans ~25 px here, so its tilt is only known to ~15 deg
        # (0.3 px of corner noise); its in-plane axes are sharp. A mirrored or
        # turned frame convention would be >= 90 deg off in the plane.
        R = cv2.Rodrigues(rvec)[0]
        n_true = T_true[:3, 2]
        assert np.degrees(np.arccos(R[:, 2] @ n_true)) < 20
        x_est = R[:, 0] - n_true * (R[:, 0] @ n_true)
        assert np.degrees(np.arccos(x_est @ T_true[:3, 0] / np.linalg.norm(x_est))) < 5
