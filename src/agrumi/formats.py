"""Every file format agrumi reads or writes, in one place.

Readers raise ``FormatError`` with one line naming the file, the field (or the
line) and what was expected. Writers are atomic: they write a temporary file
beside the target and rename it, so a crash never leaves a partial output.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import yaml

from .camera import FisheyeCamera, PinholeCamera
from .errors import FormatError
from .imu import ImuData, ImuStream


# -- atomic writing -----------------------------------------------------------------
@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` when the
    block succeeds, delete it when it fails."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes the file private (0600); an output gets the mode any new
        # file would (0666 less the umask), so that a lab's shared disk can read it
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, target)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    except (IsADirectoryError, UnicodeDecodeError) as e:
        raise FormatError(f"{path}: not a text file ({e.__class__.__name__})") from None


def read_json(path: str | Path) -> Any:
    path = Path(path)
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: line {e.lineno}: not valid JSON ({e.msg})") from None


def read_yaml(path: str | Path) -> Any:
    path = Path(path)
    text = _read_text(path)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise FormatError(f"{path}: {where}not valid YAML ({getattr(e, 'problem', e)})") from None


def write_yaml(path: str | Path, obj: Any, header: str = "") -> None:
    write_text(path, header + yaml.safe_dump(obj, sort_keys=False, default_flow_style=None, width=120))


def _field(path: Path, data: dict, key: str, kind: type | tuple = (int, float)) -> Any:
    if not isinstance(data, dict) or key not in data:
        raise FormatError(f"{path}: field '{key}' is missing")
    value = data[key]
    if kind is not None and (not isinstance(value, kind) or isinstance(value, bool)):
        raise FormatError(f"{path}: field '{key}' must be {_kind_name(kind)}, got {value!r}")
    return value


def _kind_name(kind: type | tuple) -> str:
    return "a number" if kind == (int, float) else getattr(kind, "__name__", str(kind))


# -- intrinsics ---------------------------------------------------------------------
def read_openicc_intrinsics(path: str | Path) -> FisheyeCamera:
    """OpenImuCameraCalibrator's camera JSON (``intrinsic_type: FISHEYE``), read as UMI
    does: Kannala-Brandt with 4 coefficients, fx = fy = focal_length."""
    path = Path(path)
    data = read_json(path)
    kind = _field(path, data, "intrinsic_type", str)
    if kind != "FISHEYE":
        raise FormatError(f"{path}: field 'intrinsic_type' must be 'FISHEYE' (Kannala-Brandt), got {kind!r}")
    intr = _field(path, data, "intrinsics", dict)
    f = _field(path, intr, "focal_length")
    return FisheyeCamera(
        width=int(_field(path, data, "image_width")),
        height=int(_field(path, data, "image_height")),
        fx=float(f),
        fy=float(f),
        cx=float(_field(path, intr, "principal_pt_x")),
        cy=float(_field(path, intr, "principal_pt_y")),
        k=tuple(float(_field(path, intr, f"radial_distortion_{i}")) for i in range(1, 5)),
    )


def write_openicc_intrinsics(path: str | Path, cam: FisheyeCamera, fps: float) -> None:
    write_json(
        path,
        {
            "final_reproj_error": 0.0,
            "fps": fps,
            "image_height": cam.height,
            "image_width": cam.width,
            "intrinsic_type": "FISHEYE",
            "intrinsics": {
                "aspect_ratio": cam.fy / cam.fx,
                "focal_length": cam.fx,
                "principal_pt_x": cam.cx,
                "principal_pt_y": cam.cy,
                **{f"radial_distortion_{i + 1}": cam.k[i] for i in range(4)},
                "skew": 0.0,
            },
            "nr_calib_images": 0,
            "stabelized": False,
        },
    )


def read_pinhole_intrinsics(path: str | Path) -> PinholeCamera:
    """agrumi's pinhole JSON: ``model: pinhole-opencv``, image size, fx fy cx cy and
    ``distortion`` [k1, k2, p1, p2, k3] (docs/session-format.md)."""
    path = Path(path)
    data = read_json(path)
    model = _field(path, data, "model", str)
    if model != "pinhole-opencv":
        raise FormatError(f"{path}: field 'model' must be 'pinhole-opencv', got {model!r}")
    dist = _field(path, data, "distortion", list)
    if len(dist) != 5 or not all(isinstance(d, (int, float)) for d in dist):
        raise FormatError(f"{path}: field 'distortion' must be 5 numbers [k1, k2, p1, p2, k3], got {dist!r}")
    return PinholeCamera(
        width=int(_field(path, data, "image_width")),
        height=int(_field(path, data, "image_height")),
        fx=float(_field(path, data, "fx")),
        fy=float(_field(path, data, "fy")),
        cx=float(_field(path, data, "cx")),
        cy=float(_field(path, data, "cy")),
        dist=tuple(float(d) for d in dist),
    )


def write_pinhole_intrinsics(path: str | Path, cam: PinholeCamera) -> None:
    write_json(
        path,
        {
            "model": "pinhole-opencv",
            "image_width": cam.width,
            "image_height": cam.height,
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "distortion": list(cam.dist),
        },
    )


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


# -- trajectories ---------------------------------------------------------------------
def write_tum(path: str | Path, t_s: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray, header: str = "") -> None:
    """TUM trajectory: one line ``t x y z qx qy qz qw`` per pose."""
    rows = np.column_stack([t_s, xyz, quat_xyzw])
    lines = [f"# {h}" for h in header.splitlines()] + [" ".join(f"{v:.9f}" for v in row) for row in rows]
    write_text(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (N,), xyz (N,3), quat_xyzw (N,4)) of a TUM file; '#' lines are comments."""
    path = Path(path)
    a, _ = _parse_tum(path, _read_text(path))
    return a[:, 0], a[:, 1:4], a[:, 4:8]


def _parse_tum(path: Path, text: str) -> tuple[np.ndarray, np.ndarray]:
    """(N,8) rows of a TUM text and the line number of each."""
    rows, lines = [], []
    for i, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise FormatError(f"{path}: line {i}: expected 8 values 't x y z qx qy qz qw', got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise FormatError(f"{path}: line {i}: not a number in {s!r}") from None
        lines.append(i)
    if not rows:
        raise FormatError(f"{path}: no poses")
    return np.array(rows), np.array(lines)


#: UMI's ORB-SLAM3 trajectory header (scripts_slam_pipeline reads it with pandas)
UMI_TRAJECTORY_COLUMNS = ["frame_idx", "timestamp", "state", "is_lost", "is_keyframe", "x", "y", "z", "q_x", "q_y", "q_z", "q_w"]


def write_umi_camera_trajectory(path: str | Path, t_s: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray, lost: np.ndarray) -> None:
    """UMI's ``camera_trajectory.csv``, one row per video frame, as UMI's ORB-SLAM3
    writes it: tracked rows have state 2 and is_lost ``false``; lost rows have
    state 1, is_lost ``true`` and every pose field 0 (UMI sets their q_w to 1
    before using them). No row is a keyframe: there is no map."""
    lines = [",".join(UMI_TRAJECTORY_COLUMNS)]
    for i, (t, p, q, bad) in enumerate(zip(t_s, xyz, quat_xyzw, lost)):
        if bad:
            lines.append(f"{i},{t:.6f},1,true,false,0,0,0,0,0,0,0")
        else:
            lines.append(f"{i},{t:.6f},2,false,false," + ",".join(f"{v:.9f}" for v in (*p, *q)))
    write_text(path, "\n".join(lines) + "\n")


def _csv_rows(path: Path, header: list[str], expected: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every data row of a CSV that must start with
    ``header`` exactly and have as many fields on every line."""
    import csv

    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    if not rows or rows[0] != header:
        raise FormatError(f"{path}: line 1: expected {expected}")
    for k, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise FormatError(f"{path}: line {k}: {len(r)} fields, expected {len(header)}")
    return list(enumerate(rows[1:], start=2))


def read_umi_camera_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a ``camera_trajectory.csv``; is_lost and is_keyframe as bool."""
    path = Path(path)
    rows = _csv_rows(path, UMI_TRAJECTORY_COLUMNS, f"the header {','.join(UMI_TRAJECTORY_COLUMNS)}")
    flags = {UMI_TRAJECTORY_COLUMNS.index(c) for c in ("is_lost", "is_keyframe")}
    vals = []
    for k, r in rows:
        try:
            vals.append([float(v) if i not in flags else v.lower() == "true" for i, v in enumerate(r)])
        except ValueError:
            raise FormatError(f"{path}: line {k}: non-numeric field") from None
    a = np.array(vals, float).reshape(-1, len(UMI_TRAJECTORY_COLUMNS))
    return {name: a[:, i].astype(bool) if i in flags else a[:, i] for i, name in enumerate(UMI_TRAJECTORY_COLUMNS)}


def write_csv(path: str | Path, header: list[str], rows: np.ndarray, fmt: str = "%.9g") -> None:
    with atomic_path(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=",".join(header), comments="", fmt=fmt)


def read_csv(path: str | Path, required: list[str]) -> dict[str, np.ndarray]:
    """A numeric CSV with a header line, as a dict of columns."""
    path = Path(path)
    try:
        with open(path) as f:
            header = f.readline().strip().split(",")
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise FormatError(f"{path}: line 1: missing column(s) {missing}, header is {header}")
    try:
        a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as e:
        raise FormatError(f"{path}: not a numeric CSV ({e})") from None
    return {name: a[:, i] for i, name in enumerate(header)}


# -- trajectories from other tools (agrumi evaluate / ape) ---------------------------------
TRAJECTORY_FORMATS = ("tum", "euroc", "umi", "motive")


def read_euroc_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EuRoC's ground-truth CSV (``#timestamp [ns], p_RS_R_x [m], p_RS_R_y,
    p_RS_R_z, q_RS_w, q_RS_x, q_RS_y, q_RS_z, ...``): (t s, xyz, quat xyzw)."""
    path = Path(path)
    t, rows = [], []
    for i, line in enumerate(_read_text(path).splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [x.strip() for x in s.split(",")]
        if len(parts) < 8:
            raise FormatError(f"{path}: line {i}: expected at least 8 fields 'ns, px, py, pz, qw, qx, qy, qz', got {len(parts)}")
        try:
            t.append(int(parts[0]))
            rows.append([float(x) for x in parts[1:8]])
        except ValueError:
            raise FormatError(f"{path}: line {i}: not a number in {s[:80]!r} (the timestamp must be integer nanoseconds)") from None
    if not rows:
        raise FormatError(f"{path}: no poses")
    a = np.array(rows)
    q = a[:, [4, 5, 6, 3]]  # wxyz -> xyzw
    return np.array(t, dtype=np.int64) * 1e-9, a[:, 0:3], q


@dataclass(frozen=True)
class MotiveTake:
    """A rigid body from a Motive CSV export: time since the take's first
    frame (s), position (m) and quaternion (xyzw), and the header's fields."""

    t: np.ndarray
    xyz: np.ndarray
    quat_xyzw: np.ndarray
    body: str
    frame_rate_hz: float
    start_time: str
    header: dict


_MOTIVE_UNITS = {"meters": 1.0, "centimeters": 0.01, "millimeters": 0.001}


def read_motive_csv(path: str | Path, body: str | None = None) -> MotiveTake:
    """OptiTrack Motive's CSV export (format 1.2x): the header line of
    key,value pairs, then the Type / Name / ID / Rotation-Position label rows
    and ``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,...``. Frames where the rigid
    body was not tracked (empty cells) are left out."""
    import csv

    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    if not rows or not rows[0] or rows[0][0] != "Format Version":
        raise FormatError(f"{path}: line 1: expected Motive's header 'Format Version,...'")
    head = rows[0]
    header = {head[i].strip(): head[i + 1].strip() for i in range(0, len(head) - 1, 2) if head[i].strip()}
    if header.get("Rotation Type", "Quaternion") != "Quaternion":
        raise FormatError(f"{path}: line 1: 'Rotation Type' is {header['Rotation Type']!r}; export with Quaternion")
    units = header.get("Length Units", "Meters").lower()
    if units not in _MOTIVE_UNITS:
        raise FormatError(f"{path}: line 1: 'Length Units' {header.get('Length Units')!r} is not one of Meters, Centimeters, Millimeters")
    try:
        rate = float(header.get("Export Frame Rate", header.get("Capture Frame Rate", "nan")))
    except ValueError:
        raise FormatError(f"{path}: line 1: 'Export Frame Rate' is not a number") from None
    start = next((k for k, r in enumerate(rows) if r and r[0].strip() == "Frame"), None)
    if start is None or start < 2:
        raise FormatError(f"{path}: no 'Frame,Time (Seconds),...' column row")
    labels = rows[1:start]

    def label_row(name: str) -> list[str]:
        for r in labels:
            cells = [c.strip() for c in r]
            if name in cells[:2]:
                return cells
        return []

    types, names, kinds = label_row("Type"), label_row("Name"), labels[-1]
    if not types:  # older exports leave the row label out: the row that holds "Rigid Body"
        types = next(([c.strip() for c in r] for r in labels if "Rigid Body" in r), [])
        names = labels[labels.index(next(r for r in labels if "Rigid Body" in r)) + 1] if types else []
    cols = rows[start]
    bodies = sorted({names[i] for i in range(len(types)) if types[i] == "Rigid Body" and i < len(names)})
    if not bodies:
        raise FormatError(f"{path}: no 'Rigid Body' columns (export the rigid bodies, with quaternions)")
    if body is None:
        if len(bodies) > 1:
            raise FormatError(f"{path}: {len(bodies)} rigid bodies ({', '.join(bodies)}); choose one")
        body = bodies[0]
    elif body not in bodies:
        raise FormatError(f"{path}: no rigid body {body!r}; the file has {', '.join(bodies)}")

    def col(kind: str, axis: str) -> int:
        for i in range(len(cols)):
            if i < len(types) and types[i] == "Rigid Body" and names[i] == body and kinds[i].strip() == kind and cols[i].strip() == axis:
                return i
        raise FormatError(f"{path}: rigid body {body!r} has no {kind} {axis} column")

    idx = [col("Position", a) for a in "XYZ"] + [col("Rotation", a) for a in "XYZW"]
    t, vals = [], []
    for k, r in enumerate(rows[start + 1:], start=start + 2):
        if not r or not "".join(r).strip():
            continue
        cells = [r[i].strip() if i < len(r) else "" for i in idx]
        if "" in cells:
            continue  # not tracked in this frame
        try:
            t.append(float(r[1]))
            vals.append([float(c) for c in cells])
        except (ValueError, IndexError):
            raise FormatError(f"{path}: line {k}: not a number in the time or {body!r}'s pose") from None
    if not vals:
        raise FormatError(f"{path}: rigid body {body!r} is never tracked")
    a = np.array(vals)
    q = check_unit_quaternions(path, a[:, 3:7], start + 2)
    return MotiveTake(np.array(t), a[:, 0:3] * _MOTIVE_UNITS[units], q, body, rate, header.get("Capture Start Time", ""), header)


def read_trajectory(path: str | Path, fmt: str = "tum", body: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, xyz, quat_xyzw) of a trajectory in one of TRAJECTORY_FORMATS. For
    ``umi`` the lost rows are left out and t is the CSV's timestamp."""
    if fmt == "tum":
        return read_tum(path)
    if fmt == "euroc":
        return read_euroc_groundtruth(path)
    if fmt == "motive":
        m = read_motive_csv(path, body)
        return m.t, m.xyz, m.quat_xyzw
    if fmt == "umi":
        d = read_umi_camera_trajectory(path)
        ok = ~d["is_lost"]
        if not ok.any():
            raise FormatError(f"{path}: every row is lost")
        q = np.stack([d["q_x"], d["q_y"], d["q_z"], d["q_w"]], axis=1)[ok]
        return d["timestamp"][ok], np.stack([d["x"], d["y"], d["z"]], axis=1)[ok], q
    raise FormatError(f"{path}: format '{fmt}' is not one of {', '.join(TRAJECTORY_FORMATS)}")


# -- agrumi fuse's inputs: any IMU, any pose source ------------------------------------------
IMU_CSV_COLUMNS = ["t", "wx", "wy", "wz", "ax", "ay", "az"]
POSE_CSV_COLUMNS = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
#: optional pose uncertainty: standard deviations (m, rad) over [position, world rotation vector] ...
POSE_STD_COLUMNS = ["std_x", "std_y", "std_z", "std_rx", "std_ry", "std_rz"]
#: ... or the 21 upper-triangle entries of the 6x6 covariance, cov_ij with i <= j
POSE_COV_COLUMNS = [f"cov_{i}{j}" for i in range(6) for j in range(i, 6)]
#: a quaternion further than this from unit norm is an error, not rounding
QUAT_NORM_TOL = 1e-3


def _numeric_table(path: Path, header: list[str], rows: list[tuple[int, list[str]]]) -> np.ndarray:
    out = np.empty((len(rows), len(header)))
    for k, (line, r) in enumerate(rows):
        try:
            out[k] = [float(v) for v in r]
        except ValueError:
            bad = next(name for name, v in zip(header, r) if not _is_float(v))
            raise FormatError(f"{path}: line {line}: field '{bad}' is not a number") from None
    return out


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def read_imu_csv(path: str | Path) -> ImuData:
    """An IMU CSV with the header ``t,wx,wy,wz,ax,ay,az`` (s, rad/s, m/s^2), gyro
    and accelerometer sampled together."""
    path = Path(path)
    rows = _csv_rows(path, IMU_CSV_COLUMNS, "the header " + ",".join(IMU_CSV_COLUMNS))
    if not rows:
        raise FormatError(f"{path}: no IMU samples")
    a = _numeric_table(path, IMU_CSV_COLUMNS, rows)
    return ImuData(accel=ImuStream(a[:, 0].copy(), a[:, 4:7].copy()), gyro=ImuStream(a[:, 0].copy(), a[:, 1:4].copy()))


def check_unit_quaternions(path: Path, q: np.ndarray, first_line: int | np.ndarray = 1) -> np.ndarray:
    """Quaternions normalised, or an error naming the first one that is not unit."""
    n = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(~(np.abs(n - 1) <= QUAT_NORM_TOL))
    if len(bad):
        k = bad[0]
        line = first_line[k] if isinstance(first_line, np.ndarray) else first_line + k
        raise FormatError(f"{path}: line {line}: quaternion (qx,qy,qz,qw) has norm {n[k]:.6g}, expected 1 "
                          f"(within {QUAT_NORM_TOL:g}); {len(bad)} such poses")
    return q / n[:, None]


def read_pose_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Poses of a body in some world frame: a CSV with the header
    ``t,x,y,z,qx,qy,qz,qw`` and optionally POSE_STD_COLUMNS or
    POSE_COV_COLUMNS after it, or a TUM file. (t, xyz, unit quat_xyzw, (N,6,6)
    covariance over [position, world rotation vector] or None)."""
    path = Path(path)
    text = _read_text(path)
    first = text.split("\n", 1)[0].strip()
    if not first.startswith("t,"):
        a, lines = _parse_tum(path, text)
        return a[:, 0], a[:, 1:4], check_unit_quaternions(path, a[:, 4:8], lines), None
    header = first.split(",")
    for extra, what in (([], ""), (POSE_STD_COLUMNS, " + std"), (POSE_COV_COLUMNS, " + cov")):
        if header == POSE_CSV_COLUMNS + extra:
            break
    else:
        raise FormatError(f"{path}: line 1: expected the header {','.join(POSE_CSV_COLUMNS)}, optionally followed by "
                          f"{','.join(POSE_STD_COLUMNS)} or the 21 columns cov_00..cov_55 (i <= j); got {first}")
    rows = _csv_rows(path, header, "")
    if not rows:
        raise FormatError(f"{path}: no poses")
    a = _numeric_table(path, header, rows)
    q = check_unit_quaternions(path, a[:, 4:8], 2)
    cov = None
    if extra is POSE_STD_COLUMNS:
        cov = np.zeros((len(a), 6, 6))
        cov[:, np.arange(6), np.arange(6)] = a[:, 8:14] ** 2
    elif extra is POSE_COV_COLUMNS:
        cov = np.zeros((len(a), 6, 6))
        iu = np.triu_indices(6)
        cov[:, iu[0], iu[1]] = a[:, 8:29]
        cov[:, iu[1], iu[0]] = a[:, 8:29]
    if cov is not None:
        ok = np.all(np.linalg.eigvalsh(cov) > 0, axis=1)
        if not ok.all():
            raise FormatError(f"{path}: line {2 + int(np.flatnonzero(~ok)[0])}: the pose covariance is not positive definite")
    return a[:, 0], a[:, 1:4], q, cov


# -- UMI's tag_detection.pkl -----------------------------------------------------------
def write_tag_detection_pkl(path: str | Path, frames: list[dict]) -> None:
    """UMI's ``tag_detection.pkl``: a list with one dict per frame,
    ``{"frame_idx", "time", "tag_dict": {id: {"rvec", "tvec", "corners"}}}``."""
    import pickle

    clean = [
        {
            "frame_idx": int(f["frame_idx"]),
            "time": float(f["time"]),
            "tag_dict": {int(k): {n: np.asarray(v[n]) for n in ("rvec", "tvec", "corners")} for k, v in f["tag_dict"].items()},
        }
        for f in frames
    ]
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(clean, fh)


def read_tag_detection_pkl(path: str | Path) -> list[dict]:
    import pickle

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = pickle.load(fh)
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    except (pickle.UnpicklingError, EOFError) as e:
        raise FormatError(f"{path}: not a pickle ({e})") from None
    if not isinstance(data, list) or (data and not {"frame_idx", "time", "tag_dict"} <= set(data[0])):
        raise FormatError(f"{path}: expected UMI's tag detection list of {{frame_idx, time, tag_dict}}")
    return data


# -- rig.json --------------------------------------------------------------------------
def position_std_m(cov_6x6: np.ndarray) -> float:
    """A rig camera's position 1-sigma (m): the root of its covariance's
    position trace (rig.json's ``position_std_m``)."""
    return float(np.sqrt(max(np.trace(np.asarray(cov_6x6)[:3, :3]), 0.0)))


def write_rig_json(path: str | Path, cameras: dict[str, tuple[np.ndarray, float | None, dict]],
                   covariances: dict[str, np.ndarray | None] | None = None, **extra: Any) -> None:
    """``{"cameras": {name: {"T_world_cam": 4x4, "clock_offset": s | null, "residual": {...}}}, ...extra}``,
    with session time = camera time + clock_offset (null: not known yet). With
    ``covariances``, each camera also gets ``cov_6x6`` (of [position m, rotation
    rad] of T_world_cam, world frame; null: not known) and its ``position_std_m``
    and ``rotation_std_deg``, the square roots of the two blocks' traces."""
    out = {}
    for n, (T, off, res) in cameras.items():
        c = {"T_world_cam": np.asarray(T).tolist(), "clock_offset": off, "residual": res}
        if covariances is not None:
            cov = covariances.get(n)
            cov = None if cov is None else np.asarray(cov, dtype=float)
            c["cov_6x6"] = None if cov is None else cov.tolist()
            c["position_std_m"] = None if cov is None else position_std_m(cov)
            c["rotation_std_deg"] = None if cov is None else float(np.degrees(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0))))
        out[n] = c
    write_json(path, {"cameras": out, **extra})


def read_rig_json(path: str | Path) -> dict[str, tuple[np.ndarray, float | None]]:
    """{camera: (T_world_cam (4,4), clock_offset or None)} of a rig.json (ours or the
    simulator's ground truth)."""
    path = Path(path)
    data = read_json(path)
    cams = data.get("cameras") if isinstance(data, dict) else None
    if not isinstance(cams, dict) or not cams:
        raise FormatError(f"{path}: field 'cameras' must be a non-empty mapping of camera name to pose")
    out = {}
    for name, c in cams.items():
        T = np.asarray(c.get("T_world_cam") if isinstance(c, dict) else None, dtype=float) if isinstance(c, dict) else np.zeros(0)
        if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise FormatError(f"{path}: cameras.{name}.T_world_cam must be a 4x4 rigid transform")
        off = c.get("clock_offset")
        if off is not None and not isinstance(off, (int, float)):
            raise FormatError(f"{path}: cameras.{name}.clock_offset must be a number of seconds or null")
        out[name] = (T, None if off is None else float(off))
    return out



def read_rig_covariances(path: str | Path) -> dict[str, np.ndarray | None]:
    """{camera: 6x6 covariance of [position m, rotation rad] of T_world_cam, or None}
    of a rig.json: None for a camera without ``cov_6x6`` (rig.json files written
    before it existed, the simulator's ground truth, ``rig_refined.json``) or
    with it null."""
    path = Path(path)
    read_rig_json(path)  # the same checks of the cameras and their poses
    out = {}
    for name, c in read_json(path)["cameras"].items():
        cov = c.get("cov_6x6")
        if cov is None:
            out[name] = None
            continue
        try:
            cov = np.asarray(cov, dtype=float)
        except (TypeError, ValueError):
            cov = np.zeros(0)
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12):
            raise FormatError(f"{path}: cameras.{name}.cov_6x6 must be a symmetric 6x6 matrix of numbers or null")
        out[name] = cov
    return out

# -- marker_poses.csv ------------------------------------------------------------------
MARKER_POSE_COLUMNS = (["camera", "frame", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "n_markers", "rms_px", "ambiguous"]
                       + [f"cov_{r}{c}" for r in range(6) for c in range(6)]
                       + ["alt_x", "alt_y", "alt_z", "alt_qx", "alt_qy", "alt_qz", "alt_qw"])
#: marker_poses.csv before the alternative pose columns: still read
_MARKER_POSE_COLUMNS_V1 = MARKER_POSE_COLUMNS[:-7]


def write_marker_poses(path: str | Path, rows: dict[str, list[dict]]) -> None:
    """One row per external frame: ``camera, frame, t`` (the camera's clock),
    the on-board camera's pose in the world ``x y z qx qy qz qw``, the markers
    used, the reprojection RMS (px), the ambiguity flag (0/1) and the 6x6
    covariance of [x y z rx ry rz] (row-major; rotation in rad, world frame).
    Frames without a pose have n_markers 0 and NaN elsewhere."""
    import csv

    from .geometry import pose_from_transform

    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(MARKER_POSE_COLUMNS)
        for cam, frames in rows.items():
            for r in frames:
                if r["T"] is None:
                    w.writerow([cam, r["frame"], f"{r['t']:.6f}"] + ["nan"] * 7 + [0, "nan", 0] + ["nan"] * 43)
                    continue
                t, q = pose_from_transform(r["T"])
                alt = ["nan"] * 7
                if r.get("T_alt") is not None:
                    ta, qa = pose_from_transform(r["T_alt"])
                    alt = [f"{v:.9g}" for v in (*ta, *qa)]
                w.writerow([cam, r["frame"], f"{r['t']:.6f}"] + [f"{v:.9g}" for v in (*t, *q)]
                           + [r["n_markers"], f"{r['rms_px']:.4g}", int(r["ambiguous"])] + [f"{v:.6g}" for v in np.asarray(r["cov"]).ravel()]
                           + alt)


def read_marker_poses(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """{camera: {column: array}} of a marker_poses.csv, plus ``cov`` (N,6,6) and
    the ``alt_*`` columns (NaN in a file written before them)."""
    path = Path(path)
    expected = f"the marker_poses header ({', '.join(MARKER_POSE_COLUMNS[:13])}, cov_00..cov_55, alt_x..alt_qw)"
    try:
        with open(path, newline="") as fh:
            first = fh.readline().strip().split(",")
    except (FileNotFoundError, UnicodeDecodeError):
        first = []
    if first == _MARKER_POSE_COLUMNS_V1:
        rows = [(k, r + ["nan"] * 7) for k, r in _csv_rows(path, _MARKER_POSE_COLUMNS_V1, expected)]
    else:
        rows = _csv_rows(path, MARKER_POSE_COLUMNS, expected)
    out: dict[str, list] = {}
    for k, r in rows:
        try:
            out.setdefault(r[0], []).append([float(v) for v in r[1:]])
        except ValueError:
            raise FormatError(f"{path}: line {k}: non-numeric field") from None
    res = {}
    for cam, vals in out.items():
        a = np.array(vals)
        d = {name: a[:, i] for i, name in enumerate(MARKER_POSE_COLUMNS[1:13])}
        d["frame"], d["n_markers"] = d["frame"].astype(int), d["n_markers"].astype(int)
        d["ambiguous"] = d["ambiguous"].astype(bool)
        d["cov"] = a[:, 12:48].reshape(-1, 6, 6)
        for i, name in enumerate(MARKER_POSE_COLUMNS[-7:]):
            d[name] = a[:, 48 + i]
        res[cam] = d
    return res


# -- UMI's replay buffer (dataset.zarr.zip) and dataset_plan.pkl -----------------------------
#: the keyword arguments UMI's own JPEG XL codec class takes
#: (diffusion_policy/codecs/imagecodecs_numcodecs.py). UMI registers it under
#: imagecodecs' id, so a stored config with a key it lacks (newer imagecodecs
#: add "bitspersample" and "squeeze") would stop UMI from opening the array.
UMI_JPEGXL_KEYS = ("level", "effort", "distance", "lossless", "decodingspeed", "photometric", "planar",
                   "usecontainer", "index", "keeporientation", "numthreads")


def umi_jpegxl(level: int = 99):
    """imagecodecs' JPEG XL numcodecs codec as UMI's step 07 configures it:
    lossy (UMI's class turns lossless=None into False; imagecodecs' into True),
    one thread, and a stored config that UMI's class accepts."""
    from imagecodecs.numcodecs import Jpegxl

    class UmiJpegxl(Jpegxl):
        def get_config(self) -> dict:
            c = super().get_config()
            return {"id": c["id"], **{k: c.get(k) for k in UMI_JPEGXL_KEYS}}

    return UmiJpegxl(level=level, lossless=False, numthreads=1)


class UmiReplayBufferWriter:
    """UMI's replay buffer as ``07_generate_replay_buffer.py`` saves it: zarr v2
    in a zip store, ``meta/episode_ends`` (int64, cumulative), the low-dimensional
    ``data/*`` arrays uncompressed and chunked by the first episode's length
    (what UMI's ``get_optimal_chunks`` gives for them), and the images one
    JPEG XL chunk per frame. The low-dimensional data is written whole at
    the start; images stream in with ``write_image``. The zip appears under
    its name only when ``close`` succeeds."""

    def __init__(self, path: str | Path, episode_lengths: list[int], lowdim: dict[str, np.ndarray],
                 image_shape: tuple[int, int, int] | None, level: int = 99, camera: str = "camera0_rgb"):
        import zarr

        self._atomic = atomic_path(path)
        tmp = self._atomic.__enter__()
        try:
            tmp.unlink()  # the zip store makes the file itself
            self._store = zarr.storage.ZipStore(tmp, mode="w")
            root = zarr.open_group(self._store, mode="w", zarr_format=2)
            ends = np.cumsum(np.asarray(episode_lengths, np.int64))
            meta, data = root.create_group("meta"), root.create_group("data")
            meta.create_array("episode_ends", data=ends, chunks=(max(len(ends), 1),), compressors=None)
            first = int(episode_lengths[0]) if episode_lengths else 1
            for name, arr in lowdim.items():
                data.create_array(name, data=arr, chunks=(first,) + arr.shape[1:], compressors=None)
            self._images, self._buf, self._buf_start = None, [], 0
            self._pool, self._pending = ThreadPoolExecutor(max_workers=1), None
            if image_shape is not None:
                self._images = data.create_array(camera, shape=(int(ends[-1]) if len(ends) else 0,) + tuple(image_shape), chunks=(1,) + tuple(image_shape),
                                                 dtype=np.uint8, compressors=umi_jpegxl(level), fill_value=0)
        except BaseException:
            self.abort()
            raise

    #: images written at once: zarr encodes a slice's chunks concurrently
    BATCH = 16

    def write_image(self, i: int, img: np.ndarray) -> None:
        if self._buf and i != self._buf_start + len(self._buf):
            self._flush()
        if not self._buf:
            self._buf_start = i
        self._buf.append(img)
        if len(self._buf) >= self.BATCH:
            self._flush()

    def _flush(self) -> None:
        """The buffered images written in the background, so that decoding the
        next ones overlaps their encoding; one batch in flight at most, so the
        memory stays two batches."""
        if self._buf:
            if self._pending is not None:
                self._pending.result()
            a, batch = self._buf_start, np.stack(self._buf)
            self._pending = self._pool.submit(self._images.__setitem__, slice(a, a + len(batch)), batch)
            self._buf = []

    def close(self) -> None:
        self._flush()
        if self._pending is not None:
            self._pending.result()
        self._pool.shutdown()
        self._store.close()
        self._atomic.__exit__(None, None, None)

    def abort(self) -> None:
        try:
            if getattr(self, "_pool", None) is not None:
                self._pool.shutdown(cancel_futures=True)
            if getattr(self, "_store", None) is not None:
                self._store.close()
        finally:
            self._atomic.__exit__(RuntimeError, RuntimeError("aborted"), None)


def write_umi_dataset_plan(path: str | Path, plan: list[dict]) -> None:
    """UMI's ``dataset_plan.pkl`` (``06_generate_dataset_plan.py``): one dict per
    episode, ``{"episode_timestamps": (T,), "grippers": [{"tcp_pose": (T,6),
    "gripper_width": (T,), "demo_start_pose": (6,), "demo_end_pose": (6,)}],
    "cameras": [{"video_path": str, "video_start_end": (start, end)}]}``."""
    import pickle

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(plan, fh)


# -- LeRobotDataset v3.0 ------------------------------------------------------------------
# A LeRobotDataset in the v3.0 layout, written with pyarrow and PyAV.
#
# The ``lerobot`` package is not a dependency: it brings PyTorch, torchcodec and
# Hugging Face's hub client (several GB here) to write a few parquet files and
# one video. The layout follows lerobot 0.6 (``src/lerobot/datasets/``,
# codebase v3.0), read from its source:
#
# - ``meta/info.json``: the features (``timestamp``, ``frame_index``,
#   ``episode_index``, ``index``, ``task_index`` are float32 / int64 of shape
#   (1,)), ``fps`` an integer, ``splits``, the path templates;
# - ``meta/tasks.parquet``: the task string as the pandas index ``task``, and
#   ``task_index``;
# - ``meta/episodes/chunk-000/file-000.parquet``: one row per episode with its
#   data and video locations and ``stats/<feature>/<stat>``; agrumi's provenance
#   (source video, frame range, triggers, tracking quality) in ``agrumi/*``
#   columns, which lerobot keeps;
# - ``meta/stats.json``: min, max, mean, std, count and quantiles per feature,
#   images per channel in [0, 1] with shape (3, 1, 1);
# - ``data/chunk-000/file-000.parquet``: one row per frame, vectors as
#   fixed-size lists, one row group per episode; no image column (videos);
# - ``videos/observation.images.gripper/chunk-000/file-000.mp4``: every episode
#   in one AV1 stream (lerobot's default codec, g=2, crf 30), episode e from
#   ``from_timestamp`` to ``to_timestamp``.
LEROBOT_CODEBASE_VERSION = "v3.0"
LEROBOT_IMAGE_KEY = "observation.images.gripper"
LEROBOT_STATE_NAMES = ["x", "y", "z", "rx", "ry", "rz", "gripper_width"]
LEROBOT_QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
LEROBOT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
LEROBOT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
#: lerobot's default encoder settings for RGB video
LEROBOT_VIDEO_CODEC, LEROBOT_VIDEO_G, LEROBOT_VIDEO_CRF, LEROBOT_VIDEO_PRESET = "libsvtav1", 2, 30, 12


def check_lerobot_target(out: Path) -> None:
    """A folder that exists must be a LeRobot dataset (it is replaced) or empty."""
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "meta" / "info.json").is_file())):
        raise FormatError(f"{out}: exists and is not a LeRobot dataset; choose a new or empty folder")


def lerobot_states(episodes) -> list[np.ndarray]:
    """observation.state per episode: TCP position, axis-angle, gripper width (float32)."""
    return [np.column_stack([e.tcp_pos, e.tcp_rotvec, e.width]).astype(np.float32) for e in episodes]


def lerobot_actions(state: np.ndarray) -> np.ndarray:
    """The next state; the last step holds its own (there is no next)."""
    return np.concatenate([state[1:], state[-1:]])


def lerobot_feature_stats(x: np.ndarray) -> dict:
    """lerobot's stats of (N, D) values: per dimension, count as [N]."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in LEROBOT_QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=0)
    return out


class LerobotImageStats:
    """Per-channel image statistics in [0, 1], accumulated frame by frame; the
    quantiles from per-channel histograms of the 8-bit values (exact, and
    nothing held but 3 x 256 counts)."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, img: np.ndarray) -> None:
        for c in range(3):
            self.hist[c] += np.bincount(img[..., c].ravel(), minlength=256)
        self.frames += 1

    def result(self) -> dict:
        v = np.arange(256) / 255.0
        n = self.hist.sum(axis=1)
        mean = self.hist @ v / n
        std = np.sqrt(np.maximum(self.hist @ (v * v) / n - mean ** 2, 0))
        seen = self.hist > 0
        lo = np.array([v[np.argmax(r)] for r in seen])
        hi = np.array([v[255 - np.argmax(r[::-1])] for r in seen])
        out = {k: x.reshape(3, 1, 1) for k, x in (("min", lo), ("max", hi), ("mean", mean), ("std", std))}
        out["count"] = np.array([self.frames])
        cdf = np.cumsum(self.hist, axis=1) / n[:, None]
        for q in LEROBOT_QUANTILES:
            out[f"q{int(round(q * 100)):02d}"] = np.array([v[np.searchsorted(r, q)] for r in cdf]).reshape(3, 1, 1)
        return out


def _tolist(d: dict) -> dict:
    return {k: v.tolist() for k, v in d.items()}


def _pandas_index_metadata(n_rows: int) -> bytes:
    """The pandas metadata that makes ``pd.read_parquet`` put ``task`` in the
    index, as lerobot's ``to_parquet`` of its tasks frame does (lerobot reads a
    task's string as the row's index name); without pandas as a dependency."""
    meta = {"index_columns": ["task"], "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                                           "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                         "metadata": None},
                        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                         "metadata": None}],
            "creator": {"library": "pyarrow", "version": "agrumi"}, "pandas_version": "2.2.0"}
    return json.dumps(meta).encode()


def _hf_features(features: dict) -> bytes:
    """Hugging Face ``datasets``' schema metadata for the data parquet's columns."""
    f = {}
    for k, v in features.items():
        if v["dtype"] == "video":
            continue
        value = {"dtype": v["dtype"], "_type": "Value"}
        f[k] = value if v["shape"] == [1] else {"feature": value, "length": v["shape"][0], "_type": "Sequence"}
    return json.dumps({"info": {"features": f}}).encode()


def write_lerobot(out: str | Path, episodes: list, frames: Iterable[tuple[int, np.ndarray]], options) -> None:
    """The dataset in ``out``, built in a folder beside it and renamed into place."""
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .video import VideoWriter  # video imports formats: here, not at the top

    out = Path(out)
    check_lerobot_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        fps = int(round(1.0 / float(np.median(np.diff(episodes[0].t)))))
        tasks = sorted({e.session.config.task for e in episodes})
        task_of = {t: i for i, t in enumerate(tasks)}
        w, h = options.out_res
        st = lerobot_states(episodes)
        lengths = [e.length for e in episodes]
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
        features = {
            "observation.state": {"dtype": "float32", "shape": [7], "names": LEROBOT_STATE_NAMES},
            "action": {"dtype": "float32", "shape": [7], "names": LEROBOT_STATE_NAMES},
            LEROBOT_IMAGE_KEY: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"], "info": {}},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            "frame_index": {"dtype": "int64", "shape": [1], "names": None},
            "episode_index": {"dtype": "int64", "shape": [1], "names": None},
            "index": {"dtype": "int64", "shape": [1], "names": None},
            "task_index": {"dtype": "int64", "shape": [1], "names": None},
        }
        # the data: one row group per episode, as lerobot writes it
        cols = {}
        data_path = tmp / LEROBOT_DATA_PATH.format(chunk_index=0, file_index=0)
        data_path.parent.mkdir(parents=True)
        schema = pa.schema([("observation.state", pa.list_(pa.float32(), 7)), ("action", pa.list_(pa.float32(), 7)),
                            ("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
                            ("index", pa.int64()), ("task_index", pa.int64())], metadata={"huggingface": _hf_features(features)})
        per_ep = []
        with pq.ParquetWriter(data_path, schema) as pw:
            for k, (e, s) in enumerate(zip(episodes, st)):
                T = len(s)
                a = lerobot_actions(s)
                c = {"observation.state": s, "action": a, "timestamp": (np.arange(T) / fps).astype(np.float32),
                     "frame_index": np.arange(T, dtype=np.int64), "episode_index": np.full(T, k, np.int64),
                     "index": starts[k] + np.arange(T, dtype=np.int64), "task_index": np.full(T, task_of[e.session.config.task], np.int64)}
                arrays = [pa.FixedSizeListArray.from_arrays(pa.array(c[n].reshape(-1)), 7) if n in ("observation.state", "action")
                          else pa.array(c[n]) for n in schema.names]
                pw.write_table(pa.Table.from_arrays(arrays, schema=schema))
                per_ep.append({n: lerobot_feature_stats(v) for n, v in c.items()})
                for n, v in c.items():
                    cols.setdefault(n, []).append(v)
        # the video, streamed; image stats per episode
        # lerobot's default encoder (SVT-AV1), or H.264 when PyAV was built without it
        av1 = LEROBOT_VIDEO_CODEC in av.codecs_available
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
        video_path = tmp / LEROBOT_VIDEO_PATH.format(video_key=LEROBOT_IMAGE_KEY, chunk_index=0, file_index=0)
        video = VideoWriter(video_path, w, h, fps, *((LEROBOT_VIDEO_CRF, LEROBOT_VIDEO_PRESET, LEROBOT_VIDEO_CODEC) if av1
                                                    else (18, "superfast", "libx264")), gop=LEROBOT_VIDEO_G, faststart=True)
        ends = np.cumsum(lengths)
        img_stats = [LerobotImageStats() for _ in episodes]
        all_img = LerobotImageStats()
        try:
            for i, img in _in_order(frames):
                k = int(np.searchsorted(ends, i, side="right"))
                video.write(img)
                img_stats[k].add(img)
                all_img.add(img)
        except BaseException:
            video.abort()
            raise
        video.close()
        if video.frames_written != int(ends[-1]):
            raise FormatError(f"{out}: the video gave {video.frames_written} frames for {int(ends[-1])} steps")
        features[LEROBOT_IMAGE_KEY]["info"] = {"video.height": h, "video.width": w, "video.codec": "av1" if av1 else "h264",
                                       "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": fps,
                                       "video.channels": 3, "has_audio": False, "video.g": LEROBOT_VIDEO_G,
                                       "video.crf": LEROBOT_VIDEO_CRF, "video.preset": LEROBOT_VIDEO_PRESET}
        # episodes, with their stats and agrumi's provenance
        ep_cols: dict[str, list] = {"episode_index": [], "tasks": [], "length": [], "data/chunk_index": [],
                                    "data/file_index": [], "dataset_from_index": [], "dataset_to_index": [],
                                    f"videos/{LEROBOT_IMAGE_KEY}/chunk_index": [], f"videos/{LEROBOT_IMAGE_KEY}/file_index": [],
                                    f"videos/{LEROBOT_IMAGE_KEY}/from_timestamp": [], f"videos/{LEROBOT_IMAGE_KEY}/to_timestamp": []}
        stat_cols: dict[str, list] = {}
        prov: dict[str, list] = {}
        for k, e in enumerate(episodes):
            for key, v in (("episode_index", k), ("tasks", [e.session.config.task]), ("length", e.length),
                           ("data/chunk_index", 0), ("data/file_index", 0), ("dataset_from_index", int(starts[k])),
                           ("dataset_to_index", int(starts[k] + e.length)), (f"videos/{LEROBOT_IMAGE_KEY}/chunk_index", 0),
                           (f"videos/{LEROBOT_IMAGE_KEY}/file_index", 0), (f"videos/{LEROBOT_IMAGE_KEY}/from_timestamp", starts[k] / fps),
                           (f"videos/{LEROBOT_IMAGE_KEY}/to_timestamp", (starts[k] + e.length) / fps)):
                ep_cols[key].append(v)
            stats_k = {**per_ep[k], LEROBOT_IMAGE_KEY: img_stats[k].result()}
            for feat, sd in stats_k.items():
                for stat, v in sd.items():
                    stat_cols.setdefault(f"stats/{feat}/{stat}", []).append(np.asarray(v).tolist())
            for key, v in lerobot_provenance(e).items():
                prov.setdefault(f"agrumi/{key}", []).append(v)
        ep_cols.update(stat_cols)
        ep_cols["meta/episodes/chunk_index"] = [0] * len(episodes)
        ep_cols["meta/episodes/file_index"] = [0] * len(episodes)
        ep_cols.update(prov)
        ep_path = tmp / "meta/episodes/chunk-000/file-000.parquet"
        ep_path.parent.mkdir(parents=True)
        pq.write_table(pa.Table.from_pydict(ep_cols), ep_path)
        tasks_table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
        pq.write_table(tasks_table.replace_schema_metadata({"pandas": _pandas_index_metadata(len(tasks))}), tmp / "meta/tasks.parquet")
        stats = {n: _tolist(lerobot_feature_stats(np.concatenate(v))) for n, v in cols.items()}
        stats[LEROBOT_IMAGE_KEY] = _tolist(all_img.result())
        (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=2) + "\n")
        info = {"codebase_version": LEROBOT_CODEBASE_VERSION, "robot_type": "umi_gripper", "total_episodes": len(episodes),
                "total_frames": int(ends[-1]), "total_tasks": len(tasks), "chunks_size": 1000, "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
                "data_path": LEROBOT_DATA_PATH, "video_path": LEROBOT_VIDEO_PATH, "features": features}
        (tmp / "meta/info.json").write_text(json.dumps(info, indent=4) + "\n")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def lerobot_provenance(e) -> dict:
    """Where an episode came from: the session, its video and frame range, the
    segmentation's triggers and the tracking quality."""
    s, t = e.session, e.task
    seg = {k: t.get(k) for k in ("grasp_frame", "release_frame", "grasp_time", "release_time", "end_inferred")}
    return {"session": str(s.root), "source_video": str(s.path(s.config.onboard.video)), "task_in_session": int(t["index"]),
            "frame_start": e.start, "frame_end": e.stop, "triggers": json.dumps(seg),
            "segment_quality": json.dumps(t.get("quality", {})), "tracking_quality": json.dumps(e.quality)}


def _in_order(frames: Iterable[tuple[int, np.ndarray]]) -> Iterator[tuple[int, np.ndarray]]:
    expect = 0
    for i, img in frames:
        if i != expect:
            raise FormatError(f"export: frame {i} came where {expect} was expected")
        expect += 1
        yield i, img


def _replace_dir(new: Path, target: Path) -> None:
    """``new`` renamed onto ``target``; an old dataset there is moved aside first
    and deleted only after the rename."""
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
        old.rmdir()
        target.rename(old)
    new.rename(target)
    target.chmod(0o777 & ~_umask())  # mkdtemp made it private
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
