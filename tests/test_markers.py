"""Marker detection on real photos, and marker poses over the whole fisheye image."""

import json

import cv2
import numpy as np
import pytest

from agrumi.camera import UMI_GOPRO_2_7K
from agrumi.geometry import look_at
from agrumi.markers import (
    aruco_detector,
    aruco_dictionary_file,
    aruco_object_corners,
    detect_aruco,
    marker_pose,
)


def gold_errors(root, subpixel: bool) -> dict[str, float]:
    gold = json.loads((root / "gold_corners.json").read_text())
    worst = {}
    for name, entry in gold["images"].items():
        d = entry["dictionary"]
        det = aruco_detector(aruco_dictionary_file(root / "tutorial_dict.yml") if d.startswith("custom") else d, subpixel=subpixel)
        found = detect_aruco(det, cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE))
        missing = set(map(int, entry["markers"])) - set(found)
        assert not missing, (name, missing)
        worst[name] = max(np.abs(found[int(m)] - np.asarray(c, float).reshape(4, 2)).max() for m, c in entry["markers"].items())
    return worst


def test_real_photos_reproduce_the_gold_corners(shared_data):
    """ArucoDetector finds every marker of OpenCV's four tutorial photos, its
    corners within 1 px of the gold ones (integer corners of OpenCV's own test)."""
    worst = gold_errors(shared_data / "markers/aruco", subpixel=False)
    assert max(worst.values()) <= 1.0, worst


def test_subpixel_corners_stay_close_to_the_gold_corners(shared_data):
    """With sub-pixel refinement (what agrumi uses), three photos stay within 1 px;
    on the grid board (gboriginal.png, 40 px markers with sharpening halos along
    their edges) the refined corners move up to 1.8 px from the integer gold."""
    worst = gold_errors(shared_data / "markers/aruco", subpixel=True)
    assert max(v for k, v in worst.items() if k != "gboriginal.png") <= 1.0, worst
    assert worst["gboriginal.png"] <= 2.0, worst


@pytest.mark.parametrize("off_axis_deg", [0, 45, 80, 92, 96])
def test_marker_pose_is_right_over_the_whole_fisheye_image(off_axis_deg):
    """Bearing-vector IPPE recovers a marker's pose to 1e-6 m at any angle the lens
    sees, where undistortPoints-based PnP breaks past 90 deg."""
    cam = UMI_GOPRO_2_7K
    th = np.radians(off_axis_deg)
    c = np.array([np.sin(th), 0.03, np.cos(th)])
    c *= 0.5 / np.linalg.norm(c)
    R = look_at(c, np.zeros(3), np.array([0, -1.0, 0]))[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # facing the camera
    corners, ok = cam.project(aruco_object_corners(0.05) @ R.T + c)
    assert ok.all()
    p = marker_pose(corners, 0.05, cam)
    np.testing.assert_allclose(p["tvec"], c, atol=1e-6)
    np.testing.assert_allclose(cv2.Rodrigues(p["rvec"])[0], R, atol=1e-5)
    assert not p["ambiguous"]
    und = cv2.fisheye.undistortPoints(corners.reshape(-1, 1, 2), cam.K, cam.D)
    _, _, tv = cv2.solvePnP(aruco_object_corners(0.05), und, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    naive_err = np.linalg.norm(tv.ravel() - c)
    assert (naive_err > 0.1) == (off_axis_deg > 90)


def test_face_on_marker_gives_a_finite_pose():
    """A marker seen exactly face-on along its bearing (OpenCV's IPPE_SQUARE returns
    NaN there) still gets its true pose: the finger markers face the lens like that."""
    from agrumi.sim.scene import finger_marker_poses

    cam = UMI_GOPRO_2_7K.scaled(480, 360)
    for T in finger_marker_poses(0.07):
        corners, _ = cam.project(aruco_object_corners(0.016) @ T[:3, :3].T + T[:3, 3])
        p = marker_pose(corners, 0.016, cam)
        np.testing.assert_allclose(p["tvec"], T[:3, 3], atol=1e-8)
