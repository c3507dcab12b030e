"""The stage outputs agrumi writes and reads back: UMI's ``tag_detection.pkl``,
``rig.json``, ``marker_poses.csv``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormatError
from .files import _csv_rows, atomic_path, read_json, write_json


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
