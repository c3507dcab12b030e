"""Trajectories: TUM, UMI's ``camera_trajectory.csv``, EuRoC, OptiTrack Motive,
and ``agrumi fuse``'s pose CSV.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FormatError
from .files import _csv_rows, _is_float, _numeric_table, _one_line, _printable, _read_text, _show, write_text


# -- trajectories ---------------------------------------------------------------------
def write_tum(path: str | Path, t_s: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray, header: str = "") -> None:
    """TUM trajectory: one line ``t x y z qx qy qz qw`` per pose."""
    rows = np.column_stack([t_s, xyz, quat_xyzw])
    lines = [f"# {h}" for h in header.splitlines()] + [" ".join(f"{v:.9f}" for v in row) for row in rows]
    write_text(path, "\n".join(lines) + "\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (N,), xyz (N,3), quat_xyzw (N,4)) of a TUM file; '#' lines are comments."""
    path = Path(path)
    a, lines = _parse_tum(path, _read_text(path))
    check_unit_quaternions(path, a[:, 4:8], lines)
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
    a, lines = np.array(rows), np.array(lines)
    _check_finite(path, a[:, :4], lines, ["t", "x", "y", "z"])
    return a, lines


def _check_finite(path: Path, a: np.ndarray, lines: np.ndarray, names: list[str]) -> None:
    """An error naming the line and field of the first NaN or inf in ``a`` (rows of ``lines``)."""
    bad = ~np.isfinite(a)
    if bad.any():
        k, j = np.argwhere(bad)[0]
        raise FormatError(f"{path}: line {lines[k]}: {names[j]} is {_show(a[k, j])}, expected a finite number")


#: UMI's ORB-SLAM3 trajectory header (scripts_slam_pipeline reads it with pandas)
UMI_TRAJECTORY_COLUMNS = ["frame_idx", "timestamp", "state", "is_lost", "is_keyframe", "x", "y", "z", "q_x", "q_y", "q_z", "q_w"]


def write_umi_camera_trajectory(path: str | Path, t_s: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray, lost: np.ndarray,
                                state: np.ndarray | None = None) -> None:
    """UMI's ``camera_trajectory.csv``, one row per video frame, as UMI's ORB-SLAM3
    writes it: tracked rows have state 2 and is_lost ``false``; lost rows have
    state 1, is_lost ``true`` and every pose field 0 (UMI sets their q_w to 1
    before using them). ``state`` gives ORB-SLAM3's own tracking state per
    frame instead (``agrumi slam``). No row is marked a keyframe."""
    lines = [",".join(UMI_TRAJECTORY_COLUMNS)]
    states = np.where(lost, 1, 2) if state is None else np.asarray(state)
    for i, (t, p, q, bad, s) in enumerate(zip(t_s, xyz, quat_xyzw, lost, states)):
        if bad:
            lines.append(f"{i},{t:.6f},{int(s)},true,false,0,0,0,0,0,0,0")
        else:
            lines.append(f"{i},{t:.6f},{int(s)},false,false," + ",".join(f"{v:.9f}" for v in (*p, *q)))
    write_text(path, "\n".join(lines) + "\n")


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
            bad = next(n for i, (n, v) in enumerate(zip(UMI_TRAJECTORY_COLUMNS, r)) if i not in flags and not _is_float(v))
            raise FormatError(f"{path}: line {k}: field '{bad}' is not a number") from None
    a = np.array(vals, float).reshape(-1, len(UMI_TRAJECTORY_COLUMNS))
    # UMI writes 0 in a lost row's pose, never NaN: a NaN or inf is a broken file
    _check_finite(path, a, np.arange(len(a)) + 2, UMI_TRAJECTORY_COLUMNS)
    return {name: a[:, i].astype(bool) if i in flags else a[:, i] for i, name in enumerate(UMI_TRAJECTORY_COLUMNS)}


# -- trajectories from other tools (agrumi evaluate / ape) ---------------------------------
TRAJECTORY_FORMATS = ("tum", "euroc", "umi", "motive")


def read_euroc_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """EuRoC's ground-truth CSV (``#timestamp [ns], p_RS_R_x [m], p_RS_R_y,
    p_RS_R_z, q_RS_w, q_RS_x, q_RS_y, q_RS_z, ...``): (t s, xyz, quat xyzw)."""
    path = Path(path)
    t, rows, lines = [], [], []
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
        if not -2**63 <= t[-1] < 2**63:
            raise FormatError(f"{path}: line {i}: timestamp {_show(t[-1])} ns is out of range (int64 nanoseconds)")
        lines.append(i)
    if not rows:
        raise FormatError(f"{path}: no poses")
    a, lines = np.array(rows), np.array(lines)
    _check_finite(path, a[:, :3], lines, ["p_RS_R_x", "p_RS_R_y", "p_RS_R_z"])
    q = a[:, [4, 5, 6, 3]]  # wxyz -> xyzw
    check_unit_quaternions(path, q, lines)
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
    import io

    path = Path(path)
    reader = csv.reader(io.StringIO(_read_text(path).removeprefix("\ufeff"), newline=""))  # Motive writes a BOM
    try:
        rows = list(reader)
    except csv.Error as e:
        raise FormatError(f"{path}: line {reader.line_num}: not CSV ({_one_line(e)})") from None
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
        k = labels.index(next(r for r in labels if "Rigid Body" in r)) + 1 if types else len(labels)
        names = labels[k] if k < len(labels) else []
    cols = rows[start]
    bodies = sorted({names[i] for i in range(len(types)) if types[i] == "Rigid Body" and i < len(names)})
    if not bodies:
        raise FormatError(f"{path}: no 'Rigid Body' columns (export the rigid bodies, with quaternions)")
    if body is None:
        if len(bodies) > 1:
            raise FormatError(f"{path}: {len(bodies)} rigid bodies ({', '.join(map(_printable, bodies))}); choose one")
        body = bodies[0]
    elif body not in bodies:
        raise FormatError(f"{path}: no rigid body {body!r}; the file has {', '.join(map(_printable, bodies))}")

    def col(kind: str, axis: str) -> int:
        for i in range(min(len(cols), len(types), len(names), len(kinds))):  # label rows may be short
            if types[i] == "Rigid Body" and names[i] == body and kinds[i].strip() == kind and cols[i].strip() == axis:
                return i
        raise FormatError(f"{path}: rigid body {body!r} has no {kind} {axis} column")

    idx = [col("Position", a) for a in "XYZ"] + [col("Rotation", a) for a in "XYZW"]
    t, vals, lines = [], [], []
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
        lines.append(k)
    if not vals:
        raise FormatError(f"{path}: rigid body {body!r} is never tracked")
    a, lines = np.array(vals), np.array(lines)
    _check_finite(path, np.column_stack([t, a[:, :3]]), lines, ["Time (Seconds)", "Position X", "Position Y", "Position Z"])
    q = check_unit_quaternions(path, a[:, 3:7], lines)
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
        check_unit_quaternions(Path(path), q, np.flatnonzero(ok) + 2)  # line 1 is the header
        return d["timestamp"][ok], np.stack([d["x"], d["y"], d["z"]], axis=1)[ok], q
    raise FormatError(f"{path}: format '{fmt}' is not one of {', '.join(TRAJECTORY_FORMATS)}")


POSE_CSV_COLUMNS = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
#: optional pose uncertainty: standard deviations (m, rad) over [position, world rotation vector] ...
POSE_STD_COLUMNS = ["std_x", "std_y", "std_z", "std_rx", "std_ry", "std_rz"]
#: ... or the 21 upper-triangle entries of the 6x6 covariance, cov_ij with i <= j
POSE_COV_COLUMNS = [f"cov_{i}{j}" for i in range(6) for j in range(i, 6)]
#: a quaternion further than this from unit norm is an error, not rounding
QUAT_NORM_TOL = 1e-3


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
                          f"{','.join(POSE_STD_COLUMNS)} or the 21 columns cov_00..cov_55 (i <= j); got {_show(first)}")
    rows = _csv_rows(path, header, "")
    if not rows:
        raise FormatError(f"{path}: no poses")
    a = _numeric_table(path, header, rows, finite=True)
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
        try:
            ok = np.all(np.linalg.eigvalsh(cov) > 0, axis=1)
        except np.linalg.LinAlgError:  # finite entries whose products overflow
            ok = _posdef_one_by_one(cov)
        if not ok.all():
            raise FormatError(f"{path}: line {2 + int(np.flatnonzero(~ok)[0])}: the pose covariance is not positive definite")
    return a[:, 0], a[:, 1:4], q, cov


def _posdef_one_by_one(cov: np.ndarray) -> np.ndarray:
    """Which covariances are positive definite, each on its own (eigvalsh failed on the stack)."""
    out = np.zeros(len(cov), bool)
    for k, c in enumerate(cov):
        try:
            out[k] = bool(np.all(np.linalg.eigvalsh(c) > 0))
        except np.linalg.LinAlgError:
            pass
    return out
