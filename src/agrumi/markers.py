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

import atexit
import functools

import cv2
import numpy as np

APRILTAG_FAMILY = "tag36h11"


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def aruco_dictionary_file(path) -> cv2.aruco.Dictionary:
    """A custom dictionary written by OpenCV (``nmarkers``, ``markersize``, ``marker_i``)."""
    from .errors import FormatError

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise FormatError(f"{path}: cannot open as an OpenCV dictionary file")
    d = cv2.aruco.Dictionary()
    ok = d.readDictionary(fs.root())
    fs.release()
    if not ok:
        raise FormatError(f"{path}: fields 'nmarkers', 'markersize' and 'marker_<i>' expected")
    return d


def aruco_detector(dictionary: "str | cv2.aruco.Dictionary", subpixel: bool = True) -> cv2.aruco.ArucoDetector:
    """An ArucoDetector for a predefined dictionary (by name) or a Dictionary, with
    sub-pixel corner refinement: it is what the marker poses need."""
    params = cv2.aruco.DetectorParameters()
    if subpixel:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        # converge to 0.01 px, not OpenCV's 0.1: corners then do not depend on
        # where the refinement started (a window or the whole frame)
        params.cornerRefinementMinAccuracy = 0.01
    d = aruco_dictionary(dictionary) if isinstance(dictionary, str) else dictionary
    return cv2.aruco.ArucoDetector(d, params)


def aruco_cells(dictionary: str) -> int:
    """Width of a marker of a predefined dictionary in cells, its black border included."""
    return aruco_dictionary(dictionary).markerSize + 2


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


@functools.lru_cache(maxsize=None)
def apriltag_detector(nthreads: int = 1, quad_decimate: float = 1.0, refine_edges: bool = False):
    """A pupil-apriltags detector for tag36h11, at full resolution. Edge
    refinement is off as in the AprilTag C library's reference detections
    (../shared/data/markers/apriltag), which it then reproduces to 0.15 px; it
    exists to recover from decimation, which we do not use.

    One detector per setting for the life of the process, never destroyed:
    pupil-apriltags' ``Detector.__del__`` frees the tag family before the
    detector that uses it, and crashes now and then (pupil-labs/apriltags
    issues 34, 46 and 52; it crashed our test runs at random points, whenever
    the garbage collector got to a detector). At exit its pointer is cleared,
    so ``__del__`` does nothing; the process is ending anyway."""
    from pupil_apriltags import Detector

    det = Detector(families=APRILTAG_FAMILY, nthreads=nthreads, quad_decimate=quad_decimate, refine_edges=int(refine_edges))
    atexit.register(setattr, det, "tag_detector_ptr", None)
    return det


def aruco_object_corners(size_m: float) -> np.ndarray:
    """(4,3) corners TL, TR, BR, BL of an ArUco marker in its own frame."""
    h = size_m / 2
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)


def apriltag_object_corners(size_m: float) -> np.ndarray:
    """(4,3) corners 0..3 of a pupil-apriltags detection in the tag frame."""
    h = size_m / 2
    return np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=float)


# -- poses on any camera, from bearing vectors ----------------------------------------
def _virtual_view(bearings: np.ndarray) -> np.ndarray:
    """R_virtual_cam of a virtual pinhole looking along the mean of the bearings, so
    that every bearing of a marker has z > 0 there even past 90 deg off axis."""
    z = bearings.mean(axis=0)
    # Off the centre a little: a square seen face-on exactly along the axis is
    # a degenerate input for OpenCV's IPPE_SQUARE (it returns NaN).
    z = z + 0.3 * (bearings[0] - z)
    z /= np.linalg.norm(z)
    # x = helper × z with helper = y (or x near the poles), y = z × x; written
    # out, as np.cross costs more than the pose itself on four points
    if abs(z[1]) < 0.9:
        x = np.array([z[2], 0.0, -z[0]])
    else:
        x = np.array([0.0, -z[2], z[1]])
    x /= np.sqrt(x @ x)
    y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])
    return np.stack([x, y, z])  # rows: virtual axes in camera coordinates


def planar_pose_candidates(bearings: np.ndarray, object_corners: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Both IPPE solutions for a square marker seen along four unit bearings.

    bearings (4,3) in the camera frame (any direction, past 90 deg included);
    object_corners (4,3) in the marker frame, z = 0. Returns [(R_cam_marker (3,3),
    t_cam_marker (3,), angular RMS error in rad)], best first. Working on bearings
    rather than on the z = 1 plane is what keeps this right over the whole fisheye image.
    """
    Rv = _virtual_view(bearings)
    bv = bearings @ Rv.T
    xy = (bv[:, :2] / bv[:, 2:3]).reshape(-1, 1, 2)
    _, rvecs, tvecs, _ = cv2.solvePnPGeneric(object_corners, xy, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    sols = [(rv, tv) for rv, tv in zip(rvecs, tvecs) if np.isfinite(rv).all() and np.isfinite(tv).all()]
    if not sols:  # still degenerate: one solution from SQPnP
        ok, rv, tv = cv2.solvePnP(object_corners, xy, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
        sols = [(rv, tv)] if ok else []
    out = []
    for rv, tv in sols:
        R = Rv.T @ cv2.Rodrigues(rv)[0]
        t = Rv.T @ tv.ravel()
        pred = object_corners @ R.T + t
        pred /= np.sqrt(np.einsum("ij,ij->i", pred, pred))[:, None]
        cos = np.minimum(np.maximum(np.einsum("ij,ij->i", pred, bearings), -1.0), 1.0)
        err = float(np.sqrt(np.mean(np.arccos(cos) ** 2)))
        out.append((R, t, err))
    return sorted(out, key=lambda x: x[2])


def marker_pose(corners_px: np.ndarray, size_m: float, camera, ambiguity_ratio: float = 2.0) -> dict | None:
    """Pose of a detected ArUco marker on ``camera`` (any model with ``unproject``).

    Returns UMI's tag_dict entry ``{"rvec", "tvec", "corners"}`` plus ``"err_rad"``
    (angular RMS of the chosen solution) and ``"ambiguous"`` (the other IPPE
    solution is a pose more than 5 deg away that fits nearly as well: its error
    is within ``ambiguity_ratio`` of the best's), or None if a corner lies
    outside the camera model.
    """
    rays = camera.unproject(np.asarray(corners_px, float))
    if isinstance(rays, tuple):  # the fisheye also says which pixels have a ray
        rays, ok = rays
        if not ok.all():
            return None
    cands = planar_pose_candidates(rays, aruco_object_corners(size_m))
    R, t, err = cands[0]
    ambiguous = False
    if len(cands) > 1:
        R2, _, err2 = cands[1]
        # ambiguous: the two solutions are different poses that fit about equally
        apart_deg = np.degrees(np.arccos(min(max((np.trace(R.T @ R2) - 1) / 2, -1.0), 1.0)))
        ambiguous = bool(apart_deg > 5.0 and err2 < ambiguity_ratio * max(err, 1e-9))
    return {
        "rvec": cv2.Rodrigues(R)[0].ravel(),
        "tvec": t,
        "corners": np.asarray(corners_px, float),
        "err_rad": err,
        "ambiguous": bool(ambiguous),
    }


class TrackingDetector:
    """ArUco detection that is cheap when it can be and thorough when it must.

    - Markers seen recently are searched at full resolution in a window around
      where they should be now (their last corners moved on at their last image
      velocity, grown by ``margin`` of their size).
    - Everything else is searched coarse-to-fine: on the image at ``1/coarse``
      resolution, then each candidate again at full resolution in a window, so
      the corners are the full-resolution sub-pixel ones.
    - Every ``full_every`` calls the whole image is searched at full
      resolution, so nothing small stays lost for long.

    - ``group_reach``: the markers are on one rigid body, their centres at
      most this many marker sides apart (the gripper's body markers): while
      any of them is seen, the coarse search for the others covers only the
      region within that reach of it, not the whole image.

    One instance per sequence of frames: it keeps state between calls.
    """

    def __init__(self, dictionary, ids: set[int], coarse_width: int = 320, margin: float = 0.4, full_every: int = 120,
                 memory: int = 90, coarse_every: int = 3, coarse_min_perimeter: float = 0.1, group_reach: float | None = None):
        self.fine = aruco_detector(dictionary)
        self.window_det = aruco_detector(dictionary)
        self.window_params = cv2.aruco.DetectorParameters()
        self.window_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.window_params.cornerRefinementMinAccuracy = 0.01
        self.window_params.adaptiveThreshWinSizeStep = 20  # two threshold passes, not three
        self.coarse_det = aruco_detector(dictionary, subpixel=False)
        cp = self.coarse_det.getDetectorParameters()
        cp.adaptiveThreshWinSizeStep = 20
        # only markers big on the coarse image: a small one is far, and then the
        # full search every ``full_every`` calls is soon enough
        cp.minMarkerPerimeterRate = coarse_min_perimeter
        self.coarse_det.setDetectorParameters(cp)
        self.coarse_params, self.coarse_min_perimeter, self.group_reach = cp, coarse_min_perimeter, group_reach
        self.ids, self.coarse_width, self.margin = set(ids), coarse_width, margin
        self.full_every, self.memory, self.coarse_every = full_every, memory, coarse_every
        self.last: dict[int, tuple[np.ndarray, int]] = {}  # id -> (corners, call it was last seen in)
        self.motion: dict[int, np.ndarray] = {}  # id -> corner displacement over the last call
        self.calls = 0

    def restart(self) -> None:
        """Forget every marker and search the next frame whole, as on the first
        call. Detection calls it at every keyframe (where a decoding range may
        begin), so the result does not depend on how the video was cut."""
        self.last.clear()
        self.motion.clear()
        self.calls = 0

    def _window(self, corners: np.ndarray, shape: tuple[int, int], grow: float) -> tuple[int, int, int, int]:
        lo, hi = corners.min(0), corners.max(0)
        pad = grow * max(hi - lo) + 8
        x0, y0 = np.maximum(np.floor(lo - pad).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(hi + pad).astype(int), [shape[1], shape[0]])
        return y0, y1, x0, x1

    def _in_window(self, gray: np.ndarray, win: tuple[int, int, int, int], perimeter: float) -> dict[int, np.ndarray]:
        """Detect in a window, ignoring candidates much smaller than the marker
        expected there (most of ArucoDetector's time goes into candidates)."""
        y0, y1, x0, x1 = win
        self.window_params.minMarkerPerimeterRate = float(np.clip(0.5 * perimeter / max(y1 - y0, x1 - x0), 0.03, 2.0))
        self.window_det.setDetectorParameters(self.window_params)
        found = detect_aruco(self.window_det, np.ascontiguousarray(gray[y0:y1, x0:x1]))
        return {k: v + [x0, y0] for k, v in found.items()}

    def __call__(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        """{id: (4,2) corners} of the wanted markers in a grey frame."""
        self.calls += 1
        if self.calls % self.full_every == 1 or self.full_every == 1:
            out = {k: v for k, v in detect_aruco(self.fine, gray).items() if k in self.ids}
        else:
            out = self._tracked(gray)
        for k, v in out.items():
            prev = self.last.get(k)
            if prev is not None and prev[1] == self.calls - 1:
                self.motion[k] = v - prev[0]
            else:
                self.motion.pop(k, None)
            self.last[k] = (v, self.calls)
        # a marker unseen for a while may be anywhere: stop looking where it was
        self.last = {k: v for k, v in self.last.items() if self.calls - v[1] <= self.memory}
        return out

    def _tracked(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        out: dict[int, np.ndarray] = {}
        for mid, (c, seen) in self.last.items():
            if mid in out:
                continue
            if seen == self.calls - 1 and mid in self.motion:
                c = c + self.motion[mid]  # constant image velocity: the window stays tight under fast motion
            perimeter = float(np.sum(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
            found = self._in_window(gray, self._window(c, gray.shape, self.margin), perimeter)
            out.update({k: v for k, v in found.items() if k in self.ids})
        missing = self.ids - set(out)
        # By hand (localize's tracker on a paper-preset external video, one
        # core, 2026-12-24): about 4 ms of CPU a frame, of it 1.7 ms decoding,
        # 1.1 ms this search (0.5 calls a frame at 2.2 ms), 0.5 ms the windows
        # above and 0.8 ms refine_corners_by_edges.
        # Lost markers are looked for on a ~coarse_width-wide image every few calls:
        # the storage marker matters when near, and is large in the image then.
        if missing and self.calls % self.coarse_every == 0:
            f = max(1.0, gray.shape[1] / self.coarse_width)
            y0, y1, x0, x1 = 0, gray.shape[0], 0, gray.shape[1]
            if self.group_reach is not None and out:
                # The body's other markers are near the ones seen: on the
                # external cameras this search of the whole image for the
                # markers facing away took half of the detection's time.
                allc = np.concatenate(list(out.values()))
                side = max(float(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1).max()) for c in out.values())
                y0, y1, x0, x1 = self._window(allc, gray.shape, 0.0)
                pad = int(np.ceil(self.group_reach * side))
                y0, y1, x0, x1 = max(y0 - pad, 0), min(y1 + pad, gray.shape[0]), max(x0 - pad, 0), min(x1 + pad, gray.shape[1])
            region = gray[y0:y1, x0:x1]
            small = cv2.resize(region, None, fx=1 / f, fy=1 / f, interpolation=cv2.INTER_AREA) if f > 1 else region
            if region.shape != gray.shape:
                # the same smallest marker (in pixels) as on the whole image:
                # OpenCV's minimum is a fraction of the image's size
                whole = max(gray.shape) / f
                self.coarse_params.minMarkerPerimeterRate = float(min(self.coarse_min_perimeter * whole / max(small.shape), 4.0))
                self.coarse_det.setDetectorParameters(self.coarse_params)
            found_small = detect_aruco(self.coarse_det, np.ascontiguousarray(small)) if min(small.shape) >= 8 else {}
            if region.shape != gray.shape:
                self.coarse_params.minMarkerPerimeterRate = self.coarse_min_perimeter
                self.coarse_det.setDetectorParameters(self.coarse_params)
            for mid, c in found_small.items():
                if mid in missing:
                    cf = c * f + [x0, y0]
                    perimeter = float(np.sum(np.linalg.norm(cf - np.roll(cf, 1, axis=0), axis=1)))
                    found = self._in_window(gray, self._window(cf, gray.shape, 0.5), perimeter)
                    if mid in found:
                        out[mid] = found[mid]
        return out


# -- corner refinement from the edges ----------------------------------------------------
def refine_corners_by_edges(gray: np.ndarray, corners: np.ndarray, cells: int = 6, samples: int = 10, min_contrast: float = 20.0) -> np.ndarray:
    """Corners of a dark square re-estimated as the intersections of its four
    edges, each edge a line fitted through the points where the image crosses
    half-way between the black border and the white margin.

    OpenCV's SUBPIX refinement pulls the corners of a small, blurred marker
    inwards (about 0.3 px on 30-px markers in the simulator, whose blur is
    symmetric): the marker looks smaller, so its pose comes out farther away.
    The half-way crossing of a symmetric blur sits on the true edge, so this is
    unbiased. A corner whose edges cannot be measured is kept as it was.
    ``cells``: the square's width in cells, black border included (6 for a
    4x4 ArUco marker, 8 for tag36h11): the profiles stay within the border.
    """
    c = np.asarray(corners, np.float64)
    side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    cell = side / cells
    reach = float(np.clip(0.6 * cell, 1.0, 4.0))
    offs = np.linspace(-reach, reach, 17)
    centre = c.mean(axis=0)
    # The four edges' profiles at once (one remap, no loop over profiles): this
    # ran for every marker of every external frame, and the loop was most of
    # localize's time
    A, B = c, np.roll(c, -1, axis=0)  # edge i runs from corner i to corner i+1
    d = (B - A) / np.maximum(np.linalg.norm(B - A, axis=1), 1e-9)[:, None]
    n = np.stack([d[:, 1], -d[:, 0]], axis=1)
    n[np.einsum("ij,ij->i", n, (A + B) / 2 - centre) < 0] *= -1  # outwards
    t = np.linspace(0.2, 0.8, samples)
    base = A[:, None, :] + t[None, :, None] * (B - A)[:, None, :]  # (4, samples, 2)
    pts = base[:, :, None, :] + offs[None, None, :, None] * n[:, None, None, :]  # (4, samples, offsets, 2)
    pts = pts.reshape(4 * samples, len(offs), 2)
    prof = cv2.remap(gray, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR).astype(np.float64)
    inner, outer = prof[:, :3].mean(1), prof[:, -3:].mean(1)
    mid = (inner + outer) / 2
    above = prof >= mid[:, None]
    cross = ~above[:, :-1] & above[:, 1:]
    # the crossing nearest the guessed edge (the first of equals)
    j = np.argmin(np.where(cross, np.abs(offs[:-1]), np.inf), axis=1)
    rows = np.arange(len(prof))
    p0, p1 = prof[rows, j], prof[rows, j + 1]
    f = (mid - p0) / np.maximum(p1 - p0, 1e-9)
    ok = (outer - inner > min_contrast) & cross.any(axis=1)
    where = base.reshape(-1, 2) + ((offs[j] + f * (offs[j + 1] - offs[j])))[:, None] * np.repeat(n, samples, axis=0)
    lines = []
    for i in range(4):
        e = where[i * samples:(i + 1) * samples][ok[i * samples:(i + 1) * samples]]
        if len(e) < 4:
            lines.append(None)
            continue
        m = e.mean(0)
        _, _, vt = np.linalg.svd(e - m)
        lines.append((m, vt[0]))
    out = c.copy()
    for i in range(4):
        l1, l2 = lines[(i - 1) % 4], lines[i]
        if l1 is None or l2 is None:
            continue
        (p1, d1), (p2, d2) = l1, l2
        # p1 + s d1 = p2 + u d2 by Cramer's rule (np.linalg on a 2x2 costs more than the rest)
        det = float(d2[0] * d1[1] - d1[0] * d2[1])
        if abs(det) < 1e-6:
            continue
        rx, ry = p2 - p1
        s = float(d2[0] * ry - d2[1] * rx) / det
        x = p1 + s * d1
        if np.hypot(*(x - c[i])) < max(2.0, 0.5 * cell):  # a big jump means the edges were misread
            out[i] = x
    return out
