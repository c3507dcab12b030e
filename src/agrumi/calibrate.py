"""``agrumi calibrate-camera``: an external camera's pinhole intrinsics and
OpenCV distortion from a video of a ChArUco board (OpenCV's CharucoDetector
and calibrateCamera), for users who have none. It writes the pinhole JSON
that ``session.yaml``'s ``external_cameras.*.intrinsics`` names."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import io
from .camera import PinholeCamera
from .errors import InputError
from .markers import aruco_dictionary
from .progress import ProgressFn, no_progress
from .video import VideoReader


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares (columns, rows), square and marker edges (m), dictionary."""

    squares: tuple[int, int] = (7, 5)
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_5X5_100"

    def board(self) -> cv2.aruco.CharucoBoard:
        if not 0 < self.marker_m < self.square_m:
            raise InputError(f"--marker: the marker ({self.marker_m} m) must be smaller than the square ({self.square_m} m)")
        return cv2.aruco.CharucoBoard(self.squares, self.square_m, self.marker_m, aruco_dictionary(self.dictionary))


@dataclass
class CalibrationResult:
    camera: PinholeCamera
    rms_px: float
    views_used: int
    frames_sampled: int  # every step-th frame: the ones searched for the board
    output: Path | None = None
    frames_decoded: int = 0  # what the progress bar counts


def calibrate_charuco(frames, spec: BoardSpec, max_views: int = 40, min_corners: int = 12,
                      fit_k3: bool = False) -> tuple[PinholeCamera, float, int]:
    """(camera, RMS reprojection error px, views used) from grey frames of the
    board. Views spread over the sequence are kept (at most ``max_views``).
    k3 stays 0 unless ``fit_k3``: for the modest distortion of webcams and
    action cameras in linear mode it only trades off against k1 and k2."""
    board = spec.board()
    det = cv2.aruco.CharucoDetector(board)
    obj, img, size = [], [], None
    for gray in frames:
        size = gray.shape[::-1]
        corners, ids, _, _ = det.detectBoard(gray)
        if ids is None or len(ids) < min_corners:
            continue
        o, i = board.matchImagePoints(corners, ids)
        if len(o) >= min_corners:
            obj.append(o.astype(np.float32))
            img.append(i.astype(np.float32))
    if len(obj) < 5:
        raise InputError(f"ChArUco board: seen in only {len(obj)} frames with {min_corners}+ corners; 5 are needed "
                         f"(check --squares, --square, --marker and --dictionary against the board)")
    keep = np.linspace(0, len(obj) - 1, min(max_views, len(obj))).round().astype(int)
    obj, img = [obj[k] for k in keep], [img[k] for k in keep]
    flags = 0 if fit_k3 else cv2.CALIB_FIX_K3
    rms, K, D, _, _ = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
    d = np.zeros(5)
    d[: min(5, D.size)] = D.ravel()[:5]
    cam = PinholeCamera(width=size[0], height=size[1], fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                        cy=float(K[1, 2]), dist=tuple(float(x) for x in d))
    return cam, float(rms), len(obj)


def run_calibrate_camera(video: str | Path, out: str | Path, spec: BoardSpec = BoardSpec(), step: int = 5,
                         fit_k3: bool = False, progress: ProgressFn = no_progress) -> CalibrationResult:
    """Calibrate from every ``step``-th frame of ``video``; write the pinhole JSON to ``out``."""
    video, out = Path(video), Path(out)
    if out.resolve() == video.resolve():
        raise InputError(f"{out}: the output would overwrite the video; choose another path")
    io.check_can_write(out, "intrinsics")
    frames = []
    with VideoReader(video) as r:
        n = len(r.index().pts)
        for k, f in enumerate(r.frames(gray=True)):
            if k % step == 0:
                frames.append(f)
            progress("calibrate-camera", k + 1, n)
    cam, rms, used = calibrate_charuco(frames, spec, fit_k3=fit_k3)
    io.write_pinhole_intrinsics(out, cam)
    return CalibrationResult(cam, rms, used, len(frames), out, frames_decoded=n)
