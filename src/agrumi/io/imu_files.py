"""IMU files: gopro-telemetry's layout (UMI's ``imu_data.json``) and a plain
IMU CSV for ``agrumi fuse``.
"""

from __future__ import annotations

import datetime as _dt
import itertools
import json
from pathlib import Path

import numpy as np

from ..errors import FormatError
from ..imu import ImuData, ImuStream
from .files import _csv_rows, _number, _numeric_table, _show, read_json, write_text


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
        except (KeyError, TypeError, IndexError):
            raise FormatError(f"{path}: field '1.streams.{name}.samples' is missing") from None
        if not isinstance(samples, list) or not samples:
            raise FormatError(f"{path}: field '1.streams.{name}.samples' must be a non-empty list, got {_show(samples)}")
        stream = _IMU_STREAM_NAMES[name]
        t, v = _imu_json_samples(path, stream, samples)
        # sorted by time as ORB-SLAM3 sorts; a time given twice has no order, so it is an
        # error, named by the samples' places in the file (not in the sorted order)
        order = np.argsort(t, kind="stable")
        rep = np.flatnonzero(np.diff(t[order]) == 0)
        if len(rep):
            a, b = order[rep[0]], order[rep[0] + 1]
            raise FormatError(f"{path}: {stream} sample {b}: cts {t[b] * 1e3:.6f} ms repeats sample {a}'s, "
                              f"expected distinct times; {len(rep)} such samples")
        streams[name] = ImuStream(t[order], v[order])
    return ImuData(accel=streams["ACCL"], gyro=streams["GYRO"])


_IMU_STREAM_NAMES = {"ACCL": "accel", "GYRO": "gyro"}


def _imu_json_samples(path: Path, stream: str, samples: list) -> tuple[np.ndarray, np.ndarray]:
    """(t s, values (N,3)) of a stream's samples. The checks run on whole columns
    (an hour of IMU is a million samples); only a file that fails them is read
    sample by sample, to name the first bad one."""
    try:
        cts = [s["cts"] for s in samples]
        vals = [s["value"][:3] for s in samples]
        ok = (set(map(type, cts)) <= {int, float} and set(map(type, vals)) == {list} and set(map(len, vals)) == {3}
              and set(map(type, itertools.chain.from_iterable(vals))) <= {int, float})
        if ok:
            t, v = np.array(cts, dtype=float) / 1e3, np.array(vals, dtype=float)
            ok = bool(np.isfinite(t).all() and np.isfinite(v).all())
    except (KeyError, TypeError, IndexError, OverflowError):
        ok = False
    if ok:
        return t, v
    for i, s in enumerate(samples):
        val = s.get("value") if isinstance(s, dict) else None
        if not isinstance(s, dict) or "cts" not in s or not isinstance(val, list) or len(val) < 3:
            raise FormatError(f"{path}: {stream} sample {i}: expected 'cts' (ms) and a 3-element 'value', got {_show(s)}")
        _number(path, f"{stream} sample {i}: cts", s["cts"])
        for j in range(3):
            _number(path, f"{stream} sample {i}: value[{j}]", val[j])
    raise FormatError(f"{path}: {stream}: the samples are not numbers")  # not reached: the loop names the bad one


IMU_CSV_COLUMNS = ["t", "wx", "wy", "wz", "ax", "ay", "az"]

def read_imu_csv(path: str | Path) -> ImuData:
    """An IMU CSV with the header ``t,wx,wy,wz,ax,ay,az`` (s, rad/s, m/s^2), gyro
    and accelerometer sampled together."""
    path = Path(path)
    rows = _csv_rows(path, IMU_CSV_COLUMNS, "the header " + ",".join(IMU_CSV_COLUMNS))
    if not rows:
        raise FormatError(f"{path}: no IMU samples")
    a = _numeric_table(path, IMU_CSV_COLUMNS, rows)
    if not np.isfinite(a).all():
        k, j = np.argwhere(~np.isfinite(a))[0]
        stream = "gyro" if 1 <= j <= 3 else "accel" if j >= 4 else "gyro and accel"
        raise FormatError(f"{path}: line {rows[k][0]}: {stream} sample {k}: {IMU_CSV_COLUMNS[j]} is {_show(a[k, j])}, "
                          "expected a finite number")
    return ImuData(accel=ImuStream(a[:, 0].copy(), a[:, 4:7].copy()), gyro=ImuStream(a[:, 0].copy(), a[:, 1:4].copy()))
