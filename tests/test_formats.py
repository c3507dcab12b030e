"""File formats: round trips, one-line errors naming file and line, atomic writes."""

import datetime as dt

import numpy as np
import pytest

from agrumi.errors import FormatError
from agrumi.io import (
    atomic_path,
    read_imu_json,
    read_tum,
    write_imu_json,
    write_tum,
)
from agrumi.imu import ImuData, ImuStream


def test_tum_round_trip(tmp_path):
    """What write_tum writes, read_tum reads back to 1e-9."""
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 10, 50))
    xyz = rng.normal(size=(50, 3))
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    write_tum(tmp_path / "a.tum", t, xyz, q, header="test")
    t2, xyz2, q2 = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(np.column_stack([t2, xyz2, q2]), np.column_stack([t, xyz, q]), atol=1e-9)


def test_malformed_tum_names_the_line(tmp_path):
    """A short row is reported with its file and line number."""
    (tmp_path / "b.tum").write_text("# header\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    with pytest.raises(FormatError, match=r"b.tum: line 3: expected 8 values"):
        read_tum(tmp_path / "b.tum")


def test_imu_json_round_trip_in_umi_layout(tmp_path):
    """imu_data.json has UMI's gopro-telemetry layout and reads back on the same clock."""
    t = np.arange(100) / 200.0 + 0.003
    v = np.random.default_rng(1).normal(size=(100, 3))
    write_imu_json(tmp_path / "imu.json", ImuData(ImuStream(t, v), ImuStream(t, 2 * v)), 60.0, dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc))
    import json

    raw = json.loads((tmp_path / "imu.json").read_text())
    s0 = raw["1"]["streams"]["ACCL"]["samples"][0]
    assert set(s0) == {"value", "cts", "date"} and s0["cts"] == pytest.approx(3.0) and s0["date"].endswith("Z")
    assert raw["frames/second"] == 60.0
    back = read_imu_json(tmp_path / "imu.json")
    np.testing.assert_allclose(back.accel.t_s, t, atol=1e-9)
    np.testing.assert_allclose(back.gyro.values, 2 * v, atol=1e-8)


def test_imu_json_without_gyro_names_the_field(tmp_path):
    (tmp_path / "imu.json").write_text('{"1": {"streams": {"ACCL": {"samples": [{"value": [0, 0, 9.8], "cts": 0}]}}}}')
    with pytest.raises(FormatError, match=r"imu.json: field '1.streams.GYRO.samples' is missing"):
        read_imu_json(tmp_path / "imu.json")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    """A writer that fails midway leaves neither a partial file nor a changed target."""
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_atomic_write_gives_an_ordinary_file_mode(tmp_path):
    """The temporary file is private (mkstemp's 0600); the output is not: it gets
    0666 less the umask, as any new file, so others on a shared disk can read it."""
    import os

    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "out.txt") as tmp:
            tmp.write_text("x")
    finally:
        os.umask(old)
    assert (tmp_path / "out.txt").stat().st_mode & 0o777 == 0o644
