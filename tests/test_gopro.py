"""agrumi imu on the real GoPro files in ../shared/data/gopro against GoPro's own
parser (gpmfdemo), and on an MP4 without telemetry."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from agrumi.cli import app
from agrumi.errors import FormatError
from agrumi.io import read_csv, read_imu_json, read_json
from agrumi.gopro import read_gopro_telemetry

#: the timing the issue asks: STMP cameras within 1 ms, HERO5 (a fit) within 5 ms
CLIPS = {"max-heromode": ("stmp", 1e-3), "karma": ("linear fit", 5e-3)}


@pytest.mark.parametrize("clip", sorted(CLIPS))
def test_imu_matches_gopros_parser(shared_data, clip):
    """Sample counts exactly, values within 0.001 (the reference has 3
    decimals), times within 1 ms (STMP) or 5 ms (HERO5) of gpmfdemo's."""
    ref = read_json(shared_data / "gopro/reference.json")
    g = read_gopro_telemetry(shared_data / f"gopro/{clip}.mp4")
    timing, tol = CLIPS[clip]
    assert g.timing == timing
    for key, s in (("ACCL", g.imu.accel), ("GYRO", g.imu.gyro)):
        r = ref[f"{clip}/{key}"]
        assert len(s.t_s) == r["n"] == g.n_samples[key]
        values = np.loadtxt(shared_data / f"gopro/gpmfdemo_{clip}_{key}.csv", delimiter=",")
        assert np.abs(s.values - values).max() < 1e-3, key
        t_ref = r["t0"] + np.arange(r["n"]) * (r["t1"] - r["t0"]) / r["n"]
        assert np.abs(s.t_s - t_ref).max() < tol, (key, np.abs(s.t_s - t_ref).max())
        assert abs(g.rates_hz[key] - r["rate_hz"]) / r["rate_hz"] < 2e-3
    assert g.fps == pytest.approx(30000 / 1001)


def test_camera_model_serial_and_start_time(shared_data):
    """The MP4's creation date with the timecode's time of day (the file is
    closed after it starts, so creation_time itself is later)."""
    m = read_gopro_telemetry(shared_data / "gopro/max-heromode.mp4")
    assert m.camera == "GoPro Max" and m.serial == "C3353424500199"
    assert m.start_time.isoformat().startswith("2019-11-18T15:44:35.33")  # 15:44:35 and 10 frames at 29.97 fps
    k = read_gopro_telemetry(shared_data / "gopro/karma.mp4")
    assert k.camera == "GoPro HERO5 Black" and k.start_time.isoformat().startswith("2017-04-17T19:26:48.1")


def test_cli_imu_writes_umi_json_and_csv(shared_data, tmp_path):
    r = CliRunner().invoke(app, ["imu", str(shared_data / "gopro/karma.mp4"), "-o", str(tmp_path / "imu_data.json"),
                                 "--csv", str(tmp_path / "imu.csv"), "--quiet"])
    assert r.exit_code == 0 and r.output == "", r.output
    d = read_imu_json(tmp_path / "imu_data.json")
    assert len(d.accel.t_s) == 2397 and len(d.gyro.t_s) == 4795
    raw = read_json(tmp_path / "imu_data.json")
    assert raw["frames/second"] == pytest.approx(29.97, abs=0.01) and raw["1"]["device name"] == "GoPro HERO5 Black"
    # the first accelerometer sample is 0.135 s before the first frame (19:26:48.133)
    assert raw["1"]["streams"]["ACCL"]["samples"][0]["date"].startswith("2017-04-17T19:26:47.99")
    c = read_csv(tmp_path / "imu.csv", ["t", "wx", "wy", "wz", "ax", "ay", "az"])
    assert len(c["t"]) == 4795 and np.allclose(c["wx"], d.gyro.values[:, 0], atol=1e-8)


def test_an_mp4_without_telemetry_is_a_clear_error(quick_session, tmp_path):
    video = quick_session / "onboard/video.mp4"
    with pytest.raises(FormatError, match=r"video.mp4: no 'GoPro MET' track"):
        read_gopro_telemetry(video)
    r = CliRunner().invoke(app, ["imu", str(video), "-o", str(tmp_path / "imu.json"), "--quiet"])
    assert r.exit_code == 1 and "no 'GoPro MET' track" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "imu.json").exists()


def test_raw_gpmf_stream_matches_its_golden_dump(shared_data):
    """grass.gpmf (HERO8, raw payloads): every payload's STMP, TSMP, temperature,
    sample count and first values as the reference parser printed them."""
    import re

    from agrumi.gopro import parse_gpmf

    golden = re.findall(r"  (Accelerometer|Gyroscope) - stmp:(\d+) tsmp:(\d+)\n    Temp: ([-\d.e]+) and (\d+) values like \(([^)]*)\)",
                        (shared_data / "gpmf-raw/grass.golden").read_text())
    payloads = parse_gpmf((shared_data / "gpmf-raw/grass.gpmf").read_bytes())
    ours = [(("Accelerometer" if k == "ACCL" else "Gyroscope"), p[k]) for p in payloads for k in ("ACCL", "GYRO")]
    assert len(golden) == len(ours) == 26
    for (name, stmp, tsmp, temp, n, first), (our_name, s) in zip(golden, ours):
        assert name == our_name and s["stmp_us"] == int(stmp) and s["tsmp"] == int(tsmp) and len(s["values"]) == int(n)
        assert abs(s["temperature"] - float(temp)) < 1e-5
        assert np.allclose(s["values"][0], [float(v) for v in first.split(",")], rtol=1e-6, atol=1e-9)
    g = read_gopro_telemetry(shared_data / "gpmf-raw/grass.gpmf")
    n_acc = sum(len(p["ACCL"]["values"]) for p in payloads)
    assert g.n_samples["ACCL"] == n_acc == payloads[-1]["ACCL"]["tsmp"]
    assert np.all(np.diff(g.imu.accel.t_s) > 0) and 190 < g.rates_hz["ACCL"] < 210


def test_marker_sheets_print_at_true_size(tmp_path):
    """The first sheet rendered at 300 dpi: every ArUco marker on it measures its
    size from session.yaml within 0.3 mm, and the PDF has every marker."""
    import cv2

    from agrumi.markers import aruco_detector, detect_aruco
    from agrumi.pipeline import printable_markers, run_markers
    from agrumi.plots import marker_sheets

    items = sorted(printable_markers(), key=lambda x: x[1])
    assert {round(s) for _, s, _ in items} == {16, 45, 60, 160, 200}
    n = run_markers(tmp_path / "m.pdf")
    pdf = (tmp_path / "m.pdf").read_bytes()
    assert pdf.startswith(b"%PDF") and pdf.count(b"/Type /Page\n") + pdf.count(b"/Type /Page ") >= n >= 2
    marker_sheets(tmp_path / "p1.png", items, fmt="png", dpi=300)
    img = cv2.imread(str(tmp_path / "p1.png"), cv2.IMREAD_GRAYSCALE)
    found = detect_aruco(aruco_detector("DICT_4X4_50"), img)
    sizes = {int(lbl.split(" id ")[1].split(",")[0]): s for _, s, lbl in items if lbl.startswith("DICT")}
    assert len(found) >= 8, sorted(found)
    for mid, corners in found.items():
        side_px = np.mean(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1))
        assert abs(side_px / 300 * 25.4 - sizes[mid]) < 0.3, (mid, side_px / 300 * 25.4, sizes[mid])


def test_imu_data_json_uses_umis_axis_order(shared_data, tmp_path):
    """UMI's extractor (gopro-telemetry via OpenImuCameraCalibrator) applies the
    MAX's MTRX transposed: its first accelerometer sample is (-8.6163, -0.4748,
    1.6187) where GoPro's parser gives (8.616, 0.475, 1.619) (both measured
    on this clip). agrumi's imu_data.json follows UMI; --axes gpmf, GoPro."""
    from agrumi.gopro import run_imu

    run_imu(shared_data / "gopro/max-heromode.mp4", tmp_path / "umi.json")
    run_imu(shared_data / "gopro/max-heromode.mp4", tmp_path / "gpmf.json", axes="gpmf")
    umi, gp = read_imu_json(tmp_path / "umi.json"), read_imu_json(tmp_path / "gpmf.json")
    assert np.allclose(umi.accel.values[0], [-8.6163, -0.4748, 1.6187], atol=6e-4)
    assert np.allclose(umi.gyro.values[0], [0.2226, -0.0724, -0.1555], atol=6e-4)
    assert np.allclose(gp.accel.values[0], [8.616, 0.475, 1.619], atol=6e-4)
    run_imu(shared_data / "gopro/karma.mp4", tmp_path / "k.json")  # no MTRX: both orders are one
    assert np.allclose(read_imu_json(tmp_path / "k.json").accel.values[0], [10.158, -0.852, -3.701], atol=6e-4)


def test_orientation_strings_give_the_cameras_matrix():
    """The GoPro MAX's ORIN 'XzY' and ORIO 'ZXY' rebuild the MTRX it stores
    ([[0,-1,0],[1,0,0],[0,0,1]]): the fallback for a camera without MTRX."""
    from agrumi.gopro import orientation_matrix

    assert np.array_equal(orientation_matrix("XzY", "ZXY"), [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.array_equal(orientation_matrix("XYZ", "XYZ"), np.eye(3))
    with pytest.raises(FormatError, match="ORIN 'XXY'"):
        orientation_matrix("XXY", "XYZ")
