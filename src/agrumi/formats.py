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
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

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
def write_rig_json(path: str | Path, cameras: dict[str, tuple[np.ndarray, float | None, dict]], **extra: Any) -> None:
    """``{"cameras": {name: {"T_world_cam": 4x4, "clock_offset": s | null, "residual": {...}}}, ...extra}``,
    with session time = camera time + clock_offset (null: not known yet)."""
    write_json(path, {"cameras": {n: {"T_world_cam": np.asarray(T).tolist(), "clock_offset": off, "residual": res}
                                  for n, (T, off, res) in cameras.items()}, **extra})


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


# -- marker_poses.csv ------------------------------------------------------------------
MARKER_POSE_COLUMNS = (["camera", "frame", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "n_markers", "rms_px", "ambiguous"]
                       + [f"cov_{r}{c}" for r in range(6) for c in range(6)])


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
                    w.writerow([cam, r["frame"], f"{r['t']:.6f}"] + ["nan"] * 7 + [0, "nan", 0] + ["nan"] * 36)
                    continue
                t, q = pose_from_transform(r["T"])
                w.writerow([cam, r["frame"], f"{r['t']:.6f}"] + [f"{v:.9g}" for v in (*t, *q)]
                           + [r["n_markers"], f"{r['rms_px']:.4g}", int(r["ambiguous"])] + [f"{v:.6g}" for v in np.asarray(r["cov"]).ravel()])


def read_marker_poses(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """{camera: {column: array}} of a marker_poses.csv, plus ``cov`` (N,6,6)."""
    path = Path(path)
    rows = _csv_rows(path, MARKER_POSE_COLUMNS, f"the marker_poses header ({', '.join(MARKER_POSE_COLUMNS[:13])}, cov_00..cov_55)")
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
        d["cov"] = a[:, 12:].reshape(-1, 6, 6)
        res[cam] = d
    return res
