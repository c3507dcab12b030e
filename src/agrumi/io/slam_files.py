"""ORB-SLAM3's files: its settings YAML (what ``agrumi slam`` gives it) and the
per-frame record ``agrumi slam`` writes beside UMI's ``camera_trajectory.csv``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import FormatError
from .files import read_csv, write_csv, write_text

#: ``output/slam-MODE/slam_frames.csv``: one row per on-board frame of the pass that
#: gave the trajectory. state is ORB-SLAM3's Tracking::eTrackingState (2 = OK),
#: map counts the maps ORB-SLAM3 started (0 = the first), ms the time it took
SLAM_FRAME_COLUMNS = ["frame", "t", "state", "tracked", "map", "n_points", "ms"]


def _matrix(name: str, m: np.ndarray) -> str:
    data = ", ".join(f"{v:.9f}" for v in np.asarray(m, float).ravel())
    return f"{name}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n   dt: f\n   data: [{data}]\n"


def write_orbslam_settings(path: str | Path, *, width: int, height: int, fps: float, fx: float, fy: float, cx: float, cy: float,
                           k: tuple[float, float, float, float], T_imu_cam: np.ndarray, gyro_noise: float, accel_noise: float,
                           gyro_walk: float, accel_walk: float, imu_rate_hz: float, n_features: int) -> None:
    """ORB-SLAM3's settings file (format 1.0, ``Settings.cc``): the on-board fisheye
    as ``KannalaBrandt8`` (the same model as OpenCV's fisheye and UMI's
    calibration), the IMU as ``IMU.T_b_c1`` (the camera in the IMU frame) with
    continuous-time noise densities (ORB-SLAM3 scales them by the rate), the
    ORB extractor. No atlas is saved or loaded (``agrumi slam`` maps first
    by feeding the video twice to one ORB-SLAM3)."""
    lines = ["%YAML:1.0", 'File.version: "1.0"', 'Camera.type: "KannalaBrandt8"']
    lines += [f"Camera1.{n}: {v:.9f}" for n, v in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy))]
    lines += [f"Camera1.k{i + 1}: {v:.12g}" for i, v in enumerate(k)]
    lines += [f"Camera.width: {int(width)}", f"Camera.height: {int(height)}", f"Camera.fps: {int(round(fps))}",
              "Camera.RGB: 1"]
    lines.append(_matrix("IMU.T_b_c1", np.asarray(T_imu_cam, float)).rstrip("\n"))
    lines += ["IMU.InsertKFsWhenLost: 0", f"IMU.NoiseGyro: {gyro_noise:.9g}", f"IMU.NoiseAcc: {accel_noise:.9g}",
              f"IMU.GyroWalk: {gyro_walk:.9g}", f"IMU.AccWalk: {accel_walk:.9g}", f"IMU.Frequency: {float(imu_rate_hz):.3f}"]  # a real: an integer stops ORB-SLAM3
    lines += [f"ORBextractor.nFeatures: {int(n_features)}", "ORBextractor.scaleFactor: 1.2", "ORBextractor.nLevels: 8",
              "ORBextractor.iniThFAST: 20", "ORBextractor.minThFAST: 7"]
    # the viewer is never started, but Settings.cc reads these keys all the same
    lines += ["Viewer.KeyFrameSize: 0.05", "Viewer.KeyFrameLineWidth: 1.0", "Viewer.GraphLineWidth: 0.9",
              "Viewer.PointSize: 2.0", "Viewer.CameraSize: 0.08", "Viewer.CameraLineWidth: 3.0",
              "Viewer.ViewpointX: 0.0", "Viewer.ViewpointY: -0.7", "Viewer.ViewpointZ: -3.5", "Viewer.ViewpointF: 500.0"]
    write_text(path, "\n".join(lines) + "\n")


def write_slam_frames(path: str | Path, t: np.ndarray, state: np.ndarray, tracked: np.ndarray, map_index: np.ndarray,
                      n_points: np.ndarray, ms: np.ndarray, imu_initialized: np.ndarray | None = None) -> None:
    """``imu_initialized`` (per frame, with an IMU): whether the map had its IMU
    initialised; the column is 0 throughout without one."""
    imu = np.zeros(len(t), int) if imu_initialized is None else np.asarray(imu_initialized).astype(int)
    rows = np.column_stack([np.arange(len(t)), t, state, tracked.astype(int), map_index, n_points, ms, imu])
    write_csv(path, SLAM_FRAME_COLUMNS + ["imu_initialized"], rows, fmt=["%d", "%.6f", "%d", "%d", "%d", "%d", "%.3f", "%d"])


def read_slam_frames(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of ``SLAM_FRAME_COLUMNS``, and ``imu_initialized`` (zeros in
    a file written before it was a column)."""
    d = read_csv(path, SLAM_FRAME_COLUMNS)
    if len(d["frame"]) and not np.array_equal(d["frame"], np.arange(len(d["frame"]))):
        raise FormatError(f"{path}: field 'frame' must count 0, 1, 2, ... (one row per frame)")
    d.setdefault("imu_initialized", np.zeros(len(d["frame"])))
    return d
