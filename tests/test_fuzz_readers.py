"""Fuzzing the readers (issue 16): whatever the bytes, a reader returns or
raises an AgrumiError of one line that names the file.

Each reader starts from a valid file (written by agrumi's own writer, or a
realistic sample of another tool's format) and gets it back broken: bytes
flipped, inserted, deleted, the file cut short, 0xFF, NaN, inf and 400-digit
numbers, rows made ragged, lines dropped or repeated; the JSON and YAML ones
also get their parsed tree broken (a value of another type, a key removed)
and values hypothesis makes up. ``AGRUMI_FUZZ_EXAMPLES=5000`` runs that many
examples per test instead of the quick default.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import os
import re
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agrumi import io
from agrumi.camera import UMI_GOPRO_2_7K, PinholeCamera
from agrumi.config import load_session
from agrumi.errors import AgrumiError
from agrumi.imu import ImuData, ImuStream

EXAMPLES = int(os.environ.get("AGRUMI_FUZZ_EXAMPLES") or 0)


def fuzz(default: int):
    # no example database: the working tree stays clean, and a failure prints its
    # example; the quick default is derandomized, the same examples every run
    return settings(max_examples=EXAMPLES or default, deadline=None, database=None, derandomize=not EXAMPLES,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def read_cleanly(read: Callable, path: Path, named: Path, finite: bool = False) -> None:
    """``read(path)`` returns (only finite numbers, with ``finite``), or raises an
    AgrumiError of one line naming ``named``."""
    try:
        out = read(path)
    except AgrumiError as e:
        msg = str(e)
        assert str(named) in msg, msg
        assert len(msg.splitlines()) == 1 and "\n" not in msg, msg
        return
    if finite:
        for a in _numbers(out):
            assert np.isfinite(a).all(), f"{path}: {read} returned {a}"


def _numbers(out):
    """The numeric arrays and numbers in a reader's result (tuples, dataclasses, arrays)."""
    if isinstance(out, (tuple, list, dict)):
        for x in out.values() if isinstance(out, dict) else out:
            yield from _numbers(x)
    elif dataclasses.is_dataclass(out):
        for f in dataclasses.fields(out):
            yield from _numbers(getattr(out, f.name))
    elif isinstance(out, (np.ndarray, float, int)) and not isinstance(out, bool):
        if np.asarray(out).dtype.kind in "fiu":
            yield np.asarray(out)


# -- the valid files ------------------------------------------------------------------
@dataclasses.dataclass
class Case:
    path: Path  # the file the mutations go to
    readers: list[Callable]
    named: Path  # what every message must name (the session folder, for session.yaml)
    tree: object = None  # the parsed JSON / YAML, for the structural mutations
    dump: Callable | None = None
    finite: bool = True  # what it returns holds no NaN or inf (marker_poses.csv and signals.csv do, by design)

    def __post_init__(self) -> None:
        self.valid = self.path.read_bytes()


from builders import minimal_session_config, write_motive_take  # noqa: E402


def _session(root: Path) -> Case:
    """A minimal valid session (tests/builders.py)."""
    cfg = minimal_session_config(root)
    cfg["segmentation"] = {"release_fraction": 0.5}
    (root / "session.yaml").write_text(yaml.safe_dump(cfg))
    load_session(root)  # valid to start with
    return Case(root / "session.yaml", [load_session], root, cfg, lambda o: yaml.safe_dump(o).encode())


def _poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return np.arange(n) * 0.05 + 0.01, rng.normal(size=(n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)


def _json_case(path: Path, readers: list[Callable]) -> Case:
    return Case(path, readers, path, json.loads(path.read_text()), lambda o: json.dumps(o).encode())


def _cases(root: Path) -> dict[str, Case]:
    root.mkdir(parents=True, exist_ok=True)
    cases = {"session": _session(root / "session")}
    io.write_openicc_intrinsics(root / "gopro.json", UMI_GOPRO_2_7K, 59.94)
    cases["openicc"] = _json_case(root / "gopro.json", [io.read_openicc_intrinsics])
    io.write_pinhole_intrinsics(root / "cam0.json", PinholeCamera(1280, 720, 700.5, 701.0, 640.2, 360.1, (-0.1, 0.03, 4e-4, -3e-4, 0.002)))
    cases["pinhole"] = _json_case(root / "cam0.json", [io.read_pinhole_intrinsics])

    t = np.arange(12) / 200.0 + 0.003
    v = np.random.default_rng(1).normal(size=(12, 3))
    io.write_imu_json(root / "imu_data.json", ImuData(ImuStream(t, v + [0, 0, 9.8]), ImuStream(t, v)), 59.94,
                      dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc))
    cases["imu_json"] = _json_case(root / "imu_data.json", [io.read_imu_json])
    rows = np.column_stack([t, v, v + [0, 0, 9.8]])
    io.write_csv(root / "imu.csv", io.IMU_CSV_COLUMNS, rows)
    cases["imu_csv"] = Case(root / "imu.csv", [io.read_imu_csv], root / "imu.csv")

    t, xyz, q = _poses(10)
    io.write_tum(root / "a.tum", t, xyz, q, header="fuzz")
    cases["tum"] = Case(root / "a.tum", [io.read_tum, io.read_trajectory, io.read_pose_file], root / "a.tum")
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z [],v_RS_R_x [m s^-1]"]
    lines += [f"{1403636579758555392 + int(round(tt * 1e9))},{x},{y},{z},{qw},{qx},{qy},{qz},0.0"
              for tt, (x, y, z), (qx, qy, qz, qw) in zip(t, xyz, q)]
    (root / "gt.csv").write_text("\n".join(lines) + "\n")
    cases["euroc"] = Case(root / "gt.csv", [io.read_euroc_groundtruth, lambda p: io.read_trajectory(p, "euroc")], root / "gt.csv")
    write_motive_take(root / "take.csv", t, xyz, q, untracked=3)
    # the poses, not frame_rate_hz: NaN there says the header gives no rate
    motive = lambda p: dataclasses.astuple(io.read_motive_csv(p))[:3]  # noqa: E731
    cases["motive"] = Case(root / "take.csv", [motive, lambda p: io.read_trajectory(p, "motive")], root / "take.csv")
    io.write_umi_camera_trajectory(root / "camera_trajectory.csv", t, xyz, q, np.arange(10) % 4 == 1)
    cases["umi_csv"] = Case(root / "camera_trajectory.csv", [io.read_umi_camera_trajectory, lambda p: io.read_trajectory(p, "umi")],
                            root / "camera_trajectory.csv")
    std = np.abs(np.random.default_rng(2).normal(0.01, 0.002, size=(10, 6)))
    io.write_csv(root / "poses.csv", io.POSE_CSV_COLUMNS + io.POSE_STD_COLUMNS, np.column_stack([t, xyz, q, std]))
    cases["pose_csv"] = Case(root / "poses.csv", [io.read_pose_file], root / "poses.csv")

    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 0.5]
    io.write_rig_json(root / "rig.json", {"cam0": (np.eye(4), 0.0, {"rms_px": 0.4}), "cam1": (T, -0.0123, {})},
                      covariances={"cam0": np.eye(6) * 1e-6, "cam1": None}, method="fuzz")
    cases["rig"] = _json_case(root / "rig.json", [io.read_rig_json, io.read_rig_covariances])
    T2 = np.eye(4)
    T2[:3, 3] = [0.1, 0.0, 1.0]
    frames = [{"frame": 0, "t": 0.0, "T": None},
              {"frame": 1, "t": 0.033, "T": T2, "n_markers": 2, "rms_px": 0.5, "ambiguous": False, "cov": np.eye(6) * 1e-6},
              {"frame": 2, "t": 0.066, "T": T2, "T_alt": T, "n_markers": 1, "rms_px": 0.7, "ambiguous": True, "cov": np.eye(6) * 1e-5}]
    io.write_marker_poses(root / "marker_poses.csv", {"cam0": frames, "cam1": frames[1:2]})
    cases["marker_poses"] = Case(root / "marker_poses.csv", [io.read_marker_poses], root / "marker_poses.csv", finite=False)
    tags = {0: {"rvec": np.array([0.1, 0.2, 0.3]), "tvec": np.array([0.0, 0.01, 0.07]), "corners": np.arange(8.0).reshape(4, 2)}}
    io.write_tag_detection_pkl(root / "tag_detection.pkl", [{"frame_idx": i, "time": i / 60, "tag_dict": tags if i % 2 else {}}
                                                            for i in range(3)])
    cases["tag_pkl"] = Case(root / "tag_detection.pkl", [io.read_tag_detection_pkl], root / "tag_detection.pkl")
    quality = {"left_finger_detection_rate": 1.0, "right_finger_detection_rate": 0.98, "storage_detection_rate": 0.5,
               "left_finger_longest_gap_s": 0.0, "right_finger_longest_gap_s": 0.05}
    tasks = [{"index": k, "start_time": a / 60, "end_time": b / 60, "start_frame": a, "end_frame": b,
              "grasp_time": (a + 10) / 60, "release_time": None if k else (a + 40) / 60, "grasp_frame": a + 10,
              "release_frame": None if k else a + 40, "complete": not k, "end_inferred": False, "quality": quality}
             for k, (a, b) in enumerate(((0, 120), (120, 200)))]
    io.write_json(root / "segments.json", {"agrumi_version": "0.1.0", "video": "onboard/video.mp4", "fps": 60.0, "tasks": tasks,
                                           "thresholds": {"max_gripper_width_m": 0.086}, "width_calibration": {"offset_m": 0.001},
                                           "detection_rates": {"left_finger": 0.9}})
    cases["segments"] = _json_case(root / "segments.json", [io.read_segments])
    cases["segments"].finite = False  # thresholds and the calibration are passed through unchecked
    io.write_csv(root / "signals.csv", ["frame", "t", "width_m"], np.column_stack([np.arange(5), np.arange(5) / 60, np.full(5, 0.05)]))
    cases["numeric_csv"] = Case(root / "signals.csv", [lambda p: io.read_csv(p, ["frame", "width_m"])], root / "signals.csv",
                                finite=False)
    io.write_slam_frames(root / "slam_frames.csv", np.arange(4) / 60, np.array([1, 2, 2, 3]), np.array([False, True, True, False]),
                         np.zeros(4, int), np.array([0, 90, 85, 0]), np.array([20.0, 12.5, 11.0, -1.0]))
    cases["slam_frames"] = Case(root / "slam_frames.csv", [io.read_slam_frames], root / "slam_frames.csv", finite=False)
    from agrumi.vocabulary import train_vocabulary

    rng = np.random.default_rng(0)
    voc = train_vocabulary(rng.integers(0, 256, (300, 32), dtype=np.uint8), np.arange(300) // 30, k=3, levels=5)
    io.write_dbow2_text(root / "voc.txt", voc)
    cases["dbow2"] = Case(root / "voc.txt", [io.read_dbow2_text, io.read_dbow2_header], root / "voc.txt")
    for c in cases.values():  # every reader reads its valid file
        for read in c.readers:
            read(c.path.parent if c is cases["session"] else c.path)
    return cases


@pytest.fixture(scope="module")
def cases(tmp_path_factory) -> dict[str, Case]:
    return _cases(tmp_path_factory.mktemp("fuzz"))


READERS = ["session", "openicc", "pinhole", "imu_json", "imu_csv", "tum", "euroc", "motive", "umi_csv", "pose_csv",
           "rig", "marker_poses", "tag_pkl", "segments", "numeric_csv", "slam_frames", "dbow2"]
TREES = ["session", "openicc", "pinhole", "imu_json", "rig", "segments"]


def check(case: Case, blob: bytes) -> None:
    case.path.write_bytes(blob)
    target = case.path.parent if case.path.name == "session.yaml" else case.path
    for read in case.readers:
        read_cleanly(read, target, case.named, case.finite)


# -- mutations of the bytes ---------------------------------------------------------------
#: what goes in where a number was, or anywhere
TOKENS = [b"NaN", b"nan", b"-inf", b"inf", b"Infinity", b"1e400", b"-1e400", b"1" + b"0" * 400, b"-" + b"9" * 400, b"0",
          b"-0", b"1e-400", b"", b"\xff", b"\xff\xfe", b"\x00", b'"x"', b"null", b"true", b"[]", b"{}", b"[", b"}", b",",
          b",,", b"\n", b"\r\n", b"\r", b"#", b"\xe2\x80\xa8", b"\xc3\xa4", b":", b"- ", b"'", b'"', b" ", b"\t", b"1" * 20]
NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


@st.composite
def mutated(draw, valid: bytes) -> bytes:
    data = bytearray(valid)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "ff", "number", "number", "number", "line", "field"]))
        pos = draw(st.integers(0, len(data)))
        if op == "flip" and data:
            i = min(pos, len(data) - 1)
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            data[pos:pos] = draw(st.sampled_from(TOKENS) | st.binary(min_size=1, max_size=4))
        elif op == "delete":
            del data[pos:pos + draw(st.integers(1, 16))]
        elif op == "truncate":
            del data[pos:]
        elif op == "ff" and data:
            data[min(pos, len(data) - 1)] = 0xFF
        elif op == "number":
            spans = [m.span() for m in NUMBER.finditer(bytes(data))]
            if spans:
                a, b = spans[draw(st.integers(0, len(spans) - 1))]
                data[a:b] = draw(st.sampled_from(TOKENS))
        elif op in ("line", "field"):
            lines = bytes(data).split(b"\n")
            k = draw(st.integers(0, len(lines) - 1))
            if op == "line":  # drop, repeat or swap lines: short files, repeated and backward times
                how = draw(st.sampled_from(["drop", "repeat", "swap"]))
                if how == "drop":
                    del lines[k]
                elif how == "repeat":
                    lines.insert(k, lines[k])
                else:
                    j = draw(st.integers(0, len(lines) - 1))
                    lines[k], lines[j] = lines[j], lines[k]
            else:  # ragged rows: a field dropped or added
                cells = lines[k].split(b",")
                if draw(st.booleans()) and len(cells) > 1:
                    del cells[draw(st.integers(0, len(cells) - 1))]
                else:
                    cells.insert(draw(st.integers(0, len(cells))), draw(st.sampled_from(TOKENS)))
                lines[k] = b",".join(cells)
            data = bytearray(b"\n".join(lines))
    return bytes(data)


@pytest.mark.parametrize("name", READERS)
@fuzz(60)
@given(data=st.data())
def test_reader_survives_broken_bytes(cases, name, data):
    case = cases[name]
    check(case, data.draw(mutated(case.valid), label="file"))


@pytest.mark.parametrize("name", READERS)
def test_reader_survives_an_empty_file_and_a_folder(cases, name, tmp_path):
    case = cases[name]
    check(case, b"")
    check(case, b"\xff" * 64)
    case.path.write_bytes(case.valid)
    if name != "session":  # a folder where the file should be
        folder = tmp_path / case.path.name
        folder.mkdir()
        for read in case.readers:
            read_cleanly(read, folder, folder)


# -- mutations of the parsed tree -----------------------------------------------------------
#: the numbers readers trip on, drawn as often as all other numbers together
BAD_NUMBERS = st.sampled_from([float("nan"), float("inf"), -float("inf"), 10 ** 400, -(10 ** 400), 1e308, 0, -1, True])
JSON_VALUES = st.recursive(
    BAD_NUMBERS | st.none() | st.booleans() | st.integers() | st.floats() | BAD_NUMBERS
    | st.text(max_size=8) | st.sampled_from(["cam0", "pinhole-opencv", "FISHEYE", "json", "calibration/cam0.json"]),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)


def _paths(node, prefix=()):
    """Every (path, value) of a tree of dicts and lists."""
    yield prefix, node
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield from _paths(v, prefix + (k,))


@st.composite
def broken_tree(draw, tree):
    tree = json.loads(json.dumps(tree))  # a copy
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(tree))
        path, _ = paths[draw(st.integers(0, len(paths) - 1))]
        if not path:
            tree = draw(JSON_VALUES)
            continue
        parent = tree
        for k in path[:-1]:
            parent = parent[k]
        how = draw(st.sampled_from(["replace", "replace", "delete", "add"]))
        if how == "delete":
            del parent[path[-1]]
        elif how == "add" and isinstance(parent, list):
            parent.append(draw(JSON_VALUES))
        elif how == "add":
            parent[draw(st.text(max_size=6))] = draw(JSON_VALUES)
        else:
            parent[path[-1]] = draw(JSON_VALUES)
        if not isinstance(tree, (dict, list)):
            break
    return tree


@pytest.mark.parametrize("name", TREES)
@fuzz(80)
@given(data=st.data())
def test_reader_survives_a_broken_structure(cases, name, data):
    case = cases[name]
    tree = data.draw(broken_tree(case.tree), label="tree")
    try:
        blob = case.dump(tree)
    except (ValueError, OverflowError, yaml.YAMLError):  # not writable in the format (json.dumps of a huge int)
        return
    check(case, blob)


@pytest.mark.parametrize("name", TREES)
@fuzz(20)
@given(value=JSON_VALUES)
def test_reader_survives_any_json_value(cases, name, value):
    case = cases[name]
    check(case, case.dump(value))


# -- session.yaml: what the fuzzing found in config.py (not an io reader) ------------------


def test_session_key_with_a_line_break_is_one_line(tmp_path):
    case = _session(tmp_path)
    cfg = dict(case.tree, **{"bad\rkey": 1})
    check(case, yaml.safe_dump(cfg).encode())


def test_session_path_too_long_for_the_file_system_is_a_config_error(tmp_path):
    case = _session(tmp_path)
    cfg = json.loads(json.dumps(case.tree))
    cfg["external_cameras"]["cam1"]["intrinsics"] = "calibration/" + "x" * 300 + ".json"
    check(case, yaml.safe_dump(cfg).encode())
