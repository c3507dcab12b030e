"""The stage outputs agrumi writes and reads back: UMI's ``tag_detection.pkl``,
``rig.json``, ``marker_poses.csv``, ``segments.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormatError
from .files import _csv_rows, _field, _is_float, _number, _printable, _read_text, _show, atomic_path, read_json, write_json
from .trajectories import QUAT_NORM_TOL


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


#: the only globals a tag_detection.pkl needs: numpy's arrays, dtypes and scalars
#: (numpy 1 and 2 spellings, pickle protocols 2 to 5)
_PKL_GLOBALS = {("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode")} | {
    (m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray") for n in ("_reconstruct", "scalar")} | {
    (m, "_frombuffer") for m in ("numpy.core.numeric", "numpy._core.numeric")}


def read_tag_detection_pkl(path: str | Path) -> list[dict]:
    """UMI's tag detection list (``write_tag_detection_pkl``). The unpickler loads
    numpy arrays and plain values only: a pickle naming any other class or
    function is an error, not code run."""
    import pickle

    class _Unpickler(pickle.Unpickler):
        def find_class(self, module: str, name: str):
            if (module, name) not in _PKL_GLOBALS:
                raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed")
            return super().find_class(module, name)

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = _Unpickler(fh).load()
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    except Exception as e:  # noqa: BLE001 -- broken bytes make pickle raise about anything (EOFError, KeyError, MemoryError, ...)
        raise FormatError(f"{path}: not a tag detection pickle ({e.__class__.__name__}: {_show(str(e))})") from None
    if not isinstance(data, list):
        raise FormatError(f"{path}: expected UMI's tag detection list of {{frame_idx, time, tag_dict}}, got {type(data).__name__}")
    arrays = [a for i, f in enumerate(data) for a in _detection_arrays(path, i, f)]
    if arrays and not np.isfinite(np.concatenate(arrays, axis=None)).all():  # one pass: an hour is 10^6 arrays
        for i, f in enumerate(data):
            for a in _detection_arrays(path, i, f, finite=True):
                pass
    return data


_TAG_ARRAYS = (("rvec", 3), ("tvec", 3), ("corners", 8))


def _detection_arrays(path: Path, i: int, f: Any, finite: bool = False) -> list[np.ndarray]:
    """The pose arrays of one frame of a tag_detection.pkl, checked for what its
    readers index (and, with ``finite``, for NaN and inf)."""
    if not isinstance(f, dict) or "frame_idx" not in f or "time" not in f or "tag_dict" not in f:
        raise FormatError(f"{path}: frame {i}: expected a dict with frame_idx, time and tag_dict, got {_show(f)}")
    if type(f["frame_idx"]) is not int:
        _number(path, f"frame {i}: frame_idx", _plain(f["frame_idx"]), integer=True)
    if not (type(f["time"]) is float and math.isfinite(f["time"])):
        _number(path, f"frame {i}: time", _plain(f["time"]))
    if not isinstance(f["tag_dict"], dict):
        raise FormatError(f"{path}: frame {i}: tag_dict is {_show(f['tag_dict'])}, expected a dict of tag id to pose")
    out = []
    for tid, tag in f["tag_dict"].items():
        if not isinstance(tag, dict):
            raise FormatError(f"{path}: frame {i}: tag {_show(tid)} is {_show(tag)}, expected a dict of rvec, tvec, corners")
        for key, size in _TAG_ARRAYS:
            a = tag.get(key)
            if not (type(a) is np.ndarray and a.dtype.kind in "fiu" and a.size == size):  # else the slow way, as a list may be
                try:
                    a = np.asarray(a, dtype=float)
                except (TypeError, ValueError, OverflowError):
                    a = np.zeros(0)
            if a.size != size or (finite and not np.isfinite(a).all()):
                raise FormatError(f"{path}: frame {i}: tag {_show(tid)}: {key} must be {size} finite numbers")
            out.append(a)
    return out


def _plain(v: Any) -> Any:
    """A numpy scalar as the Python number it holds (UMI's pickles have both)."""
    return v.item() if isinstance(v, np.generic) else v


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
        try:  # ragged rows, strings or a 400-digit number are no matrix
            T = np.asarray(c.get("T_world_cam"), dtype=float) if isinstance(c, dict) else np.zeros(0)
        except (TypeError, ValueError, OverflowError):
            T = np.zeros(0)
        if (T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1])
                or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)):
            raise FormatError(f"{path}: cameras.{_printable(name)}.T_world_cam must be a 4x4 rigid transform (rows of 4 finite numbers)")
        off = c.get("clock_offset")
        if off is not None:
            off = _number(path, f"cameras.{_printable(name)}.clock_offset", off)
        out[name] = (T, off)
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
        except (TypeError, ValueError, OverflowError):
            cov = np.zeros(0)
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T, rtol=1e-6, atol=1e-12):
            raise FormatError(f"{path}: cameras.{_printable(name)}.cov_6x6 must be a symmetric 6x6 matrix of numbers or null")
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

    from ..geometry import pose_from_transform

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
    first = _read_text(path).split("\n", 1)[0].strip().split(",")
    if first == _MARKER_POSE_COLUMNS_V1:
        rows = [(k, r + ["nan"] * 7) for k, r in _csv_rows(path, _MARKER_POSE_COLUMNS_V1, expected)]
    else:
        rows = _csv_rows(path, MARKER_POSE_COLUMNS, expected)
    out: dict[str, list] = {}
    for k, r in rows:
        try:
            vals = [float(v) for v in r[1:]]
        except ValueError:
            bad = next(n for n, v in zip(MARKER_POSE_COLUMNS[1:], r[1:]) if not _is_float(v))
            raise FormatError(f"{path}: line {k}: field '{bad}' is not a number") from None
        _check_marker_pose(path, k, vals)
        out.setdefault(r[0], []).append(vals)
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


_MP = {n: i - 1 for i, n in enumerate(MARKER_POSE_COLUMNS)}  # index in a row's numbers (after camera)


def _check_marker_pose(path: Path, line: int, v: list[float]) -> None:
    """What the readers of marker_poses.csv rely on: integral frame and marker
    count, a finite time, an ambiguity flag of 0 or 1, and a pose (and its
    alternative) either absent (x NaN) or finite with a unit quaternion."""
    def fail(name: str, expected: str) -> None:
        raise FormatError(f"{path}: line {line}: field '{name}' is {_show(v[_MP[name]])}, expected {expected}")

    for name in ("frame", "n_markers"):
        x = v[_MP[name]]
        if not (np.isfinite(x) and x >= 0 and float(x).is_integer()):
            fail(name, "a non-negative integer")
    if not np.isfinite(v[_MP["t"]]):
        fail("t", "a finite number")
    if v[_MP["ambiguous"]] not in (0.0, 1.0):
        fail("ambiguous", "0 or 1")
    for p in ("", "alt_"):
        pose = np.array(v[_MP[p + "x"]:_MP[p + "qw"] + 1])
        if np.isnan(pose[0]):
            continue  # no pose in this frame (no alternative)
        bad = np.flatnonzero(~np.isfinite(pose))
        if len(bad):
            fail(f"{p}{'x y z qx qy qz qw'.split()[bad[0]]}", "a finite number")
        n = float(np.linalg.norm(pose[3:]))
        if not abs(n - 1) <= QUAT_NORM_TOL:
            raise FormatError(f"{path}: line {line}: quaternion ({p}qx,{p}qy,{p}qz,{p}qw) has norm {n:.6g}, expected 1")


# -- segments.json ---------------------------------------------------------------------
def read_segments(path: str | Path) -> dict:
    """A segments.json as ``agrumi segment`` writes it (docs/session-format.md),
    checked: ``fps`` a positive number and ``tasks`` a list of tasks, each with
    an integer ``index`` (unique), ``start_frame`` <= ``end_frame``,
    ``start_time`` <= ``end_time`` (finite s), a boolean ``complete`` and, when
    given, ``end_inferred`` a boolean, the grasp and release times (s) and
    frames null or numbers, ``quality`` a mapping. Frames and the index come
    back as int, times as float; the other fields as they are."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a mapping with 'fps' and 'tasks' at the top level, got {_show(data)}")
    data["fps"] = _number(path, "field 'fps'", _field(path, data, "fps", None), positive=True)
    tasks = _field(path, data, "tasks", list)
    seen: dict[int, int] = {}
    for i, task in enumerate(tasks):
        if not isinstance(task, dict):
            raise FormatError(f"{path}: field 'tasks[{i}]' is {_show(task)}, expected a mapping of the task's fields")

        def field(key: str, kind: str, optional: bool = False) -> Any:
            where = f"field 'tasks[{i}].{key}'"
            if key not in task:
                if optional:
                    return None
                raise FormatError(f"{path}: {where} is missing")
            v = task[key]
            if v is None and optional:
                return None
            if kind == "bool":
                if not isinstance(v, bool):
                    raise FormatError(f"{path}: {where} is {_show(v)}, expected true or false")
                return v
            v = _number(path, where, v, integer=kind == "int")
            if kind == "int" and v < 0:
                raise FormatError(f"{path}: {where} is {v}, expected a non-negative integer")
            task[key] = v
            return v

        k = field("index", "int")
        if k in seen:
            raise FormatError(f"{path}: field 'tasks[{i}].index' is {k}, the index of tasks[{seen[k]}] too; expected unique indices")
        seen[k] = i
        a, b = field("start_frame", "int"), field("end_frame", "int")
        if b < a:
            raise FormatError(f"{path}: field 'tasks[{i}].end_frame' is {b}, expected at least start_frame {a}")
        a, b = field("start_time", "float"), field("end_time", "float")
        if b < a:
            raise FormatError(f"{path}: field 'tasks[{i}].end_time' is {b}, expected at least start_time {a}")
        field("complete", "bool")
        field("end_inferred", "bool", optional=True)
        for event in ("grasp", "release"):
            field(f"{event}_time", "float", optional=True)
            field(f"{event}_frame", "int", optional=True)
        if task.get("quality") is not None and not isinstance(task["quality"], dict):
            raise FormatError(f"{path}: field 'tasks[{i}].quality' is {_show(task['quality'])}, expected a mapping")
    return data
