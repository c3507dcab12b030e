"""Builders the tests share: a minimal valid session folder and an OptiTrack
Motive take, written as a user's tools would write them."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agrumi.camera import UMI_GOPRO_2_7K, PinholeCamera
from agrumi.imu import UMI_GOPRO_T_IMU_CAM
from agrumi.io import write_openicc_intrinsics, write_pinhole_intrinsics

IDENTITY = {"translation": [0.0, 0.0, 0.0], "rotation_xyzw": [0.0, 0.0, 0.0, 1.0]}


def minimal_session_config(root: Path) -> dict:
    """The files of a minimal valid session folder (placeholder media, real
    calibrations) and its session.yaml as a dict, not yet written."""
    for f in ("onboard/video.mp4", "onboard/imu_data.json", "external/cam0.mp4", "external/cam1.mp4"):
        (root / f).parent.mkdir(parents=True, exist_ok=True)
        (root / f).write_bytes(b"")
    write_openicc_intrinsics(root / "calibration/gopro.json", UMI_GOPRO_2_7K, 59.94)
    for c in ("cam0", "cam1"):
        write_pinhole_intrinsics(root / f"calibration/{c}.json", PinholeCamera(1280, 720, 700, 700, 640, 360))
    cfg = {
        "format_version": 1,
        "onboard": {
            "video": "onboard/video.mp4",
            "intrinsics": "calibration/gopro.json",
            "imu": {"source": "json", "path": "onboard/imu_data.json", "T_imu_cam": {"matrix": UMI_GOPRO_T_IMU_CAM.tolist()}},
        },
        "gripper": {"body_markers": [{"id": 2, "size_m": 0.06, "group": "cube", "T_cam_marker": IDENTITY}], "tcp_offset_m": [0, 0.04, 0.17]},
        "storage_marker": {"id": 12, "size_m": 0.16},
        "external_cameras": {
            c: {"video": f"external/{c}.mp4", "intrinsics": f"calibration/{c}.json", "tag": {"id": i, "size_m": 0.2, "T_tag_cam": IDENTITY}}
            for i, c in enumerate(("cam0", "cam1"))
        },
        "thresholds": {"max_gripper_width_m": 0.086, "max_fruit_size_m": 0.075, "storage_leave_distance_m": 0.6},
    }
    return cfg


MOTIVE_HEAD = ("Format Version,1.23,Take Name,pick,Capture Frame Rate,120.000000,Export Frame Rate,100.000000,"
               "Capture Start Time,2026-06-01 09.00.00.000 AM,Rotation Type,Quaternion,Length Units,Millimeters,Coordinate Space,Global")


def write_motive_take(path: Path, t: np.ndarray, xyz_m: np.ndarray, q_xyzw: np.ndarray, untracked: int) -> None:
    """Motive's CSV export of one rigid body "gripper" (millimetres, quaternions),
    frame ``untracked`` left empty as Motive writes a frame it lost."""
    rows = [MOTIVE_HEAD, "", ",Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body",
            ",Name,gripper,gripper,gripper,gripper,gripper,gripper,gripper,gripper",
            ",ID,1,1,1,1,1,1,1,1",
            ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error",
            "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,"]
    for k, (tt, (x, y, z), (qx, qy, qz, qw)) in enumerate(zip(t, xyz_m * 1000, q_xyzw)):
        rows.append(f"{k},{tt:.6f},{qx},{qy},{qz},{qw},{x},{y},{z},0.0002" if k != untracked else f"{k},{tt:.6f},,,,,,,,")
    Path(path).write_text("\n".join(rows) + "\n")


def run_agrumi(*args, env: dict | None = None, kill_when=None, timeout: float = 600) -> int:
    """``agrumi ARGS --quiet`` in a subprocess; ``kill_when()`` true sends it (and
    its worker processes) SIGKILL. Returns the exit code (-9 when killed)."""
    e = {**os.environ, **(env or {})}
    # its own process group: a kill takes the detection's worker processes too
    p = subprocess.Popen([sys.executable, "-m", "agrumi", *args, "--quiet"], env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         start_new_session=True)
    t0 = time.monotonic()
    while p.poll() is None and time.monotonic() - t0 < timeout:
        if kill_when is not None and kill_when():
            os.killpg(p.pid, signal.SIGKILL)
            break
        time.sleep(0.05)
    p.communicate(timeout=60)
    return p.returncode


def tree_digest(root: Path) -> dict[str, str]:
    """{path under root: sha256} of every file under ``root``."""
    import hashlib

    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def copy_session(src: Path, outputs: Path | None, dst: Path, drop: tuple[str, ...] = ()) -> Path:
    """A session at ``dst``: ``src``'s inputs linked, ``outputs`` (an output/
    folder, e.g. conftest's pristine one; None: none) copied but for the stages in ``drop``."""
    from agrumi.stages import STAGES

    dst.mkdir()
    if outputs is not None:
        shutil.copytree(outputs, dst / "output", ignore=shutil.ignore_patterns("clips", "umi", ".*", "report.html", "run.log"))
    for p in src.iterdir():
        if p.name == "output":
            continue
        elif p.is_dir():
            (dst / p.name).symlink_to(p.resolve())
        else:
            shutil.copy2(p, dst / p.name)
    for stage in drop:
        (dst / "output" / "records" / f"{stage}.json").unlink(missing_ok=True)
        for n in STAGES[stage].writes:
            q = dst / "output" / n.rstrip("/")
            shutil.rmtree(q) if q.is_dir() else q.unlink(missing_ok=True)
    return dst
