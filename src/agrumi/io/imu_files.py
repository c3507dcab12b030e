"""IMU files: gopro-telemetry's layout (UMI's ``imu_data.json``) and a plain
IMU CSV for ``agrumi fuse``.
"""

from __future__ import annotations

import datetime as _dt
import json
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..imu import ImuData, ImuStream
from .files import _csv_rows, _numeric_table, read_json, write_text


# -- IMU: gopro-telemetry layout (UMI's imu_data.json) ---------------------------------
def write_imu_json(path: str | Path, imu: ImuData, fps: float, start: _dt.datetime, device: str = "agrumi simulator") -> None:
    """``imu_data.json`` as gopro-telemetry writes it and UMI's ORB-SLAM3 reads it:
    ``["1"]["streams"]["ACCL"|"GYRO"]["samples"][i] = {value, cts (ms), date}``."""

    def stream(s: ImuStream, name: str, units: str) -> dict:
        samples = [
            {
                "value": [round(float(v), 9) for v in val],
                "cts": round(float(t) * 1e3, 6),
                "date": (start + _dt.timedelta(seconds=float(t))).isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            }
            for t, val in zip(s.t_s, s.values)
        ]
        return {"samples": samples, "name": name, "units": units}

    obj = {
        "1": {
            "streams": {
                "ACCL": stream(imu.accel, "Accelerometer", "m/s2"),
                "GYRO": stream(imu.gyro, "Gyroscope", "rad/s"),
            },
            "device name": device,
        },
        "frames/second": fps,
    }
    write_text(path, json.dumps(obj, separators=(",", ":")) + "\n")


def read_imu_json(path: str | Path) -> ImuData:
    """Read an ``imu_data.json`` (gopro-telemetry layout). Times are cts / 1000 on the
    IMU clock; samples are sorted by time as ORB-SLAM3's reader sorts them."""
    path = Path(path)
    data = read_json(path)
    streams = {}
    for name in ("ACCL", "GYRO"):
        try:
            samples = data["1"]["streams"][name]["samples"]
        except (KeyError, TypeError):
            raise FormatError(f"{path}: field '1.streams.{name}.samples' is missing") from None
        if not samples:
            raise FormatError(f"{path}: field '1.streams.{name}.samples' is empty")
        try:
            t = np.array([s["cts"] for s in samples], dtype=float) / 1e3
            v = np.array([s["value"][:3] for s in samples], dtype=float)
        except (KeyError, TypeError, ValueError, IndexError):
            raise FormatError(f"{path}: '1.streams.{name}.samples' entries need 'cts' (ms) and a 3-element 'value'") from None
        if v.shape != (len(t), 3):
            raise FormatError(f"{path}: '1.streams.{name}.samples' values must have 3 elements")
        order = np.argsort(t, kind="stable")
        streams[name] = ImuStream(t[order], v[order])
    return ImuData(accel=streams["ACCL"], gyro=streams["GYRO"])


IMU_CSV_COLUMNS = ["t", "wx", "wy", "wz", "ax", "ay", "az"]

def read_imu_csv(path: str | Path) -> ImuData:
    """An IMU CSV with the header ``t,wx,wy,wz,ax,ay,az`` (s, rad/s, m/s^2), gyro
    and accelerometer sampled together."""
    path = Path(path)
    rows = _csv_rows(path, IMU_CSV_COLUMNS, "the header " + ",".join(IMU_CSV_COLUMNS))
    if not rows:
        raise FormatError(f"{path}: no IMU samples")
    a = _numeric_table(path, IMU_CSV_COLUMNS, rows)
    return ImuData(accel=ImuStream(a[:, 0].copy(), a[:, 4:7].copy()), gyro=ImuStream(a[:, 0].copy(), a[:, 1:4].copy()))
