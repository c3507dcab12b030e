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


def _boxes_mm(fig):
    """Every label's and footer's drawn extent, and every marker with its quiet
    zone, as (x0, y0, x1, y1) mm on the page."""
    from agrumi.plots import QUIET_MM

    r = fig.canvas.get_renderer()
    ax = fig.axes[0]
    texts = [(t.get_text(), t.get_window_extent(r).extents / fig.dpi * 25.4) for t in ax.texts]
    marks = []
    for im in ax.images:
        x0, x1, y0, y1 = im.get_extent()
        marks.append(("marker", np.array([x0 - QUIET_MM, y0 - QUIET_MM, x1 + QUIET_MM, y1 + QUIET_MM])))
    return texts + marks


def test_marker_sheets_labels_never_overlap_and_pages_are_a4_unless_too_big(tmp_path):
    """The simulator's markers, with two notes: on every page no two labels,
    notes or quiet zones intersect (matplotlib's own text extents) and all lie
    inside the page; the 16-160 mm markers are on A4 pages, each 200 mm tag
    (too big for A4 with its margins) on A3; agrumi markers writes those pages."""
    from typer.testing import CliRunner

    from agrumi.cli import app
    from agrumi.pipeline import printable_markers
    from agrumi.plots import A3_MM, A4_MM, marker_figures

    items = sorted(printable_markers(), key=lambda x: x[1])
    notes = ["Not printed: the tag under cam2 (external_cameras.cam2.tag): its id or size is still a placeholder in session.yaml"] * 2
    figs, places = marker_figures(items, "agrumi markers", notes)
    pages = [tuple(np.round(f.get_size_inches() * 25.4, 3)) for f in figs]
    assert pages == [A4_MM, A4_MM, A3_MM, A3_MM], pages
    assert [pages[p.page] for p in places] == [A3_MM if s > 168 else A4_MM for _, s, _ in items]
    for fig, (W, H) in zip(figs, pages):
        boxes = _boxes_mm(fig)
        assert len(boxes) >= 4
        for name, (x0, y0, x1, y1) in boxes:
            assert 0 < x0 < x1 < W and 0 < y0 < y1 < H, (name, x0, y0, x1, y1)
        for i, (a, ba) in enumerate(boxes):
            for b, bb in boxes[i + 1:]:
                overlap = min(ba[2], bb[2]) > max(ba[0], bb[0]) and min(ba[3], bb[3]) > max(ba[1], bb[1])
                assert not overlap, (a, ba, b, bb)
    # page 1: both 16 mm fingers, side by side, their labels apart
    fingers = [p for p, (_, s, _) in zip(places, items) if s == 16]
    assert [p.page for p in fingers] == [0, 0] and fingers[0].label_box[2] < fingers[1].label_box[0]
    r = CliRunner().invoke(app, ["markers", "--pdf", str(tmp_path / "m.pdf")])
    assert r.exit_code == 0 and "4 pages" in r.output, r.output
    import re

    boxes = re.findall(rb"/MediaBox \[ 0 0 ([\d.]+) ([\d.]+) \]", (tmp_path / "m.pdf").read_bytes())
    assert [(round(float(w) / 72 * 25.4), round(float(h) / 72 * 25.4)) for w, h in boxes] == [(210, 297)] * 2 + [(297, 420)] * 2
