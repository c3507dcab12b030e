"""Fiducial markers: ArUco (OpenCV ArucoDetector) and AprilTag tag36h11 (pupil-apriltags).

Marker frames (docs/conventions.md):
- ArUco, as OpenCV's ``SOLVEPNP_IPPE_SQUARE``: origin at the centre, x right,
  y up (as printed), z out of the marker towards the viewer. Corners TL, TR, BR, BL
  are at (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).
- AprilTag, as pupil-apriltags' pose: origin at the centre, z into the tag (away
  from a viewer facing it); for a tag printed upright (OpenCV >= 5 prints tags as
  the official apriltag-imgs), x points to the viewer's left and y up. Corner i
  of a detection is at (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).
"""

from __future__ import annotations

import cv2
import numpy as np

APRILTAG_FAMILY = "tag36h11"


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def aruco_detector(name: str, subpixel: bool = True) -> cv2.aruco.ArucoDetector:
    """An ArucoDetector for a predefined dictionary, with sub-pixel corner refinement."""
    params = cv2.aruco.DetectorParameters()
    if subpixel:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(aruco_dictionary(name), params)


def detect_aruco(detector: cv2.aruco.ArucoDetector, gray: np.ndarray) -> dict[int, np.ndarray]:
    """{id: (4,2) corners TL, TR, BR, BL} of the markers found in a grey image."""
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


def aruco_marker_image(dictionary: str, marker_id: int, cells_px: int = 16) -> np.ndarray:
    """Grey uint8 image of a marker with its black border (no white margin)."""
    d = aruco_dictionary(dictionary)
    side = (d.markerSize + 2) * cells_px
    return cv2.aruco.generateImageMarker(d, marker_id, side, borderBits=1)


def apriltag_image(tag_id: int, cells_px: int = 16) -> np.ndarray:
    """Grey uint8 image of a tag36h11 tag out to its black border (8 cells; the
    tag's size is this square's edge)."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.generateImageMarker(d, tag_id, 8 * cells_px, borderBits=1)


def apriltag_detector(nthreads: int = 1, quad_decimate: float = 1.0, refine_edges: bool = True):
    """A pupil-apriltags detector for tag36h11."""
    from pupil_apriltags import Detector

    return Detector(families=APRILTAG_FAMILY, nthreads=nthreads, quad_decimate=quad_decimate, refine_edges=int(refine_edges))


def aruco_object_corners(size_m: float) -> np.ndarray:
    """(4,3) corners TL, TR, BR, BL of an ArUco marker in its own frame."""
    h = size_m / 2
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)


def apriltag_object_corners(size_m: float) -> np.ndarray:
    """(4,3) corners 0..3 of a pupil-apriltags detection in the tag frame."""
    h = size_m / 2
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)
