"""agrumi export: UMI's replay buffer and a LeRobotDataset from the quick session."""

from __future__ import annotations

import json
import pickle
import shutil
import zipfile

import av
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agrumi import io
from agrumi.config import load_session
from agrumi.errors import AgrumiError
from agrumi.export import (
    ExportOptions,
    crop_resize,
    episode_image,
    inpaint_tag,
    run_export,
)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float(10 * np.log10(255 ** 2 / mse)) if mse > 0 else np.inf


@pytest.fixture(scope="module")
def quick_session(quick_session, pristine_output, tmp_path_factory):
    """This file's own copy of the shared session: a UMI export writes UMI's
    output/umi/ (the dataset plan, the demos' links) into the session."""
    from builders import copy_session

    return copy_session(quick_session, pristine_output, tmp_path_factory.mktemp("export") / "s")


@pytest.fixture(scope="module")
def umi_export(quick_session, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "dataset.zarr.zip"
    return run_export([quick_session], out, "umi"), out


def test_umi_replay_buffer_round_trip(quick_session, umi_export):
    """Keys, dtypes, shapes and chunking as UMI's step 07 writes them; episode
    ends from the complete tasks; poses equal the fused TCP trajectory at the
    task frames; decoded images within 35 dB of the same processing."""
    import zarr
    from imagecodecs.numcodecs import register_codecs

    res, out = umi_export
    register_codecs()
    tasks = [t for t in io.read_json(quick_session / "output/segments.json")["tasks"] if t["complete"]]
    assert res.episodes == len(tasks) >= 2 and not res.usage[0].dropped
    lengths = [t["end_frame"] - t["start_frame"] for t in tasks]
    store = zarr.storage.ZipStore(out, mode="r")
    root = zarr.open_group(store, mode="r", zarr_format=2)
    ends = root["meta/episode_ends"][:]
    assert ends.dtype == np.int64 and ends.tolist() == np.cumsum(lengths).tolist()
    N = int(ends[-1])
    data = root["data"]
    expect = {"robot0_eef_pos": ((N, 3), np.float32), "robot0_eef_rot_axis_angle": ((N, 3), np.float32),
              "robot0_gripper_width": ((N, 1), np.float32), "robot0_demo_start_pose": ((N, 6), np.float64),
              "robot0_demo_end_pose": ((N, 6), np.float64), "camera0_rgb": ((N, 224, 224, 3), np.uint8)}
    assert set(data.array_keys()) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert data[k].shape == shape and data[k].dtype == dtype, k
    assert data["camera0_rgb"].chunks == (1, 224, 224, 3)
    assert data["robot0_eef_pos"].chunks == (lengths[0], 3)  # UMI's get_optimal_chunks on the first episode
    # the stored codec config: lossy level 99, only keys UMI's own JpegXl class accepts
    with zipfile.ZipFile(out) as z:
        cfg = json.loads(z.read("data/camera0_rgb/.zarray"))["compressor"]
        assert json.loads(z.read("data/robot0_eef_pos/.zarray"))["compressor"] is None
    assert cfg["id"] == "imagecodecs_jpegxl" and cfg["level"] == 99 and cfg["lossless"] is False
    assert set(cfg) - {"id"} <= set(io.UMI_JPEGXL_KEYS)
    # poses: the fused TCP at the task frames
    _, xyz, q = io.read_tum(quick_session / "output/tcp_trajectory.tum")
    rv = Rotation.from_quat(q).as_rotvec()
    pos, rot = data["robot0_eef_pos"][:], data["robot0_eef_rot_axis_angle"][:]
    start, end = data["robot0_demo_start_pose"][:], data["robot0_demo_end_pose"][:]
    width = io.read_csv(quick_session / "output/signals.csv", ["width_m"])["width_m"]
    b = 0
    for t, n in zip(tasks, lengths):
        a0, a1 = t["start_frame"], t["end_frame"]
        np.testing.assert_allclose(pos[b:b + n], xyz[a0:a1], atol=1e-6)
        np.testing.assert_allclose(rot[b:b + n], rv[a0:a1], atol=1e-6)
        np.testing.assert_allclose(start[b:b + n], np.tile(np.r_[xyz[a0], rv[a0]], (n, 1)), atol=1e-9)
        np.testing.assert_allclose(end[b:b + n], np.tile(np.r_[xyz[a1 - 1], rv[a1 - 1]], (n, 1)), atol=1e-9)
        ok = np.isfinite(width[a0:a1])
        np.testing.assert_allclose(data["robot0_gripper_width"][b:b + n, 0][ok], width[a0:a1][ok], atol=1e-6)
        b += n
    assert 0.0 < np.nanmin(width) and np.nanmax(data["robot0_gripper_width"][:]) < 0.1  # metres
    # images: the same processing of the same frames, decoded from JPEG XL
    s = load_session(quick_session)
    det = io.read_tag_detection_pkl(quick_session / "output/tag_detection.pkl")
    polys = [np.asarray(p) for p in s.config.onboard.mask_polygons]
    f0 = tasks[1]["start_frame"]
    wanted = {f0: lengths[0], f0 + 37: lengths[0] + 37}
    with av.open(str(s.path(s.config.onboard.video))) as c:
        for f, fr in enumerate(c.decode(video=0)):
            if f in wanted:
                img = fr.to_ndarray(format="rgb24")
                corners = [np.asarray(v["corners"]).reshape(4, 2) for v in det[f]["tag_dict"].values()]
                ref = episode_image(img, corners, polys, ExportOptions())
                got = data["camera0_rgb"][wanted[f]]
                assert _psnr(got, ref) > 35, f
                # against the plain crop and resize: the tags and the gripper were removed
                assert _psnr(got, crop_resize(img, (224, 224))) < _psnr(got, ref)
            if f > max(wanted):
                break
    store.close()


def test_umi_dataset_plan(quick_session, umi_export):
    """dataset_plan.pkl as UMI's step 06 makes it: the same episodes, poses and
    frame ranges, the video and tag detections where step 07 looks for them."""
    res, _ = umi_export
    plan_path = quick_session / "output/umi/dataset_plan.pkl"
    assert res.plans == [plan_path]
    plan = pickle.loads(plan_path.read_bytes())
    tasks = [t for t in io.read_json(quick_session / "output/segments.json")["tasks"] if t["complete"]]
    assert len(plan) == len(tasks)
    _, xyz, q = io.read_tum(quick_session / "output/tcp_trajectory.tum")
    demos = plan_path.parent / "demos"
    for ep, t in zip(plan, tasks):
        (g,), (cam,) = ep["grippers"], ep["cameras"]
        a, b = cam["video_start_end"]
        assert (a, b) == (t["start_frame"], t["end_frame"]) and len(ep["episode_timestamps"]) == b - a
        assert g["tcp_pose"].shape == (b - a, 6) and g["gripper_width"].shape == (b - a,)
        np.testing.assert_allclose(g["tcp_pose"][:, :3], xyz[a:b])
        np.testing.assert_allclose(g["demo_start_pose"], g["tcp_pose"][0])
        video = demos / cam["video_path"]
        assert video.resolve() == (quick_session / "onboard/video.mp4").resolve()
        assert (video.parent / "tag_detection.pkl").resolve() == (quick_session / "output/tag_detection.pkl").resolve()


def test_lerobot_export_agrees_with_itself(quick_session, tmp_path):
    """info.json, the data and episodes parquet files, the tasks, the stats and
    the video agree: features, episode lengths, fps, timestamps, actions."""
    import pyarrow.parquet as pq

    out = tmp_path / "lerobot"
    res = run_export([quick_session], out, "lerobot")
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 60
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    non_video = {k for k, v in info["features"].items() if v["dtype"] != "video"}
    assert set(data.column_names) == non_video
    assert str(data.schema.field("observation.state").type) == "fixed_size_list<element: float>[7]"  # as datasets writes a Sequence
    assert info["total_frames"] == data.num_rows == sum(e["length"] for e in eps)
    assert info["total_episodes"] == len(eps) == res.episodes and info["splits"] == {"train": f"0:{len(eps)}"}
    ep_idx = data.column("episode_index").to_numpy()
    fi = data.column("frame_index").to_numpy()
    ts = data.column("timestamp").to_numpy()
    state = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False))
    action = np.stack(data.column("action").to_numpy(zero_copy_only=False))
    assert np.array_equal(data.column("index").to_numpy(), np.arange(data.num_rows))
    tasks = [t for t in io.read_json(quick_session / "output/segments.json")["tasks"] if t["complete"]]
    key = "observation.images.gripper"
    for k, e in enumerate(eps):
        m = ep_idx == k
        assert e["episode_index"] == k and m.sum() == e["length"] == e["dataset_to_index"] - e["dataset_from_index"]
        assert np.array_equal(fi[m], np.arange(e["length"]))
        np.testing.assert_allclose(ts[m], fi[m] / info["fps"], atol=1e-6)
        np.testing.assert_array_equal(action[m][:-1], state[m][1:])  # the action is the next state
        assert e[f"videos/{key}/to_timestamp"] - e[f"videos/{key}/from_timestamp"] == pytest.approx(e["length"] / 60)
        assert (e["agrumi/frame_start"], e["agrumi/frame_end"]) == (tasks[k]["start_frame"], tasks[k]["end_frame"])
        assert e["agrumi/source_video"].endswith("onboard/video.mp4")
        assert json.loads(e["agrumi/triggers"])["grasp_frame"] == tasks[k]["grasp_frame"]
        assert e["tasks"] == [load_session(quick_session).config.task]
    # the TCP position and width in the state are the UMI export's
    _, xyz, _ = io.read_tum(quick_session / "output/tcp_trajectory.tum")
    np.testing.assert_allclose(state[ep_idx == 0][:, :3], xyz[tasks[0]["start_frame"]:tasks[0]["end_frame"]], atol=1e-6)
    # tasks: the string is the index, as lerobot reads it
    import pandas as pd

    tdf = pd.read_parquet(out / "meta/tasks.parquet")
    assert tdf.index.name == "task" and tdf.iloc[0].name == load_session(quick_session).config.task
    assert tdf["task_index"].tolist() == [0]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(info["features"])
    assert np.allclose(stats["observation.state"]["mean"], state.mean(0), atol=1e-5)
    assert np.array(stats[key]["mean"]).shape == (3, 1, 1) and 0 < np.min(stats[key]["mean"]) < 1
    # the video: one frame per step at the dataset's rate and size
    with av.open(str(out / f"videos/{key}/chunk-000/file-000.mp4")) as c:
        s = c.streams.video[0]
        assert int(s.average_rate) == info["fps"]
        assert [s.codec_context.height, s.codec_context.width, 3] == info["features"][key]["shape"]
        n = sum(1 for _ in c.decode(s))
    assert n == info["total_frames"]


def test_export_drops_tasks_below_the_quality_bar(quick_session, tmp_path):
    """A bar no task meets drops them all, with the reason, and writes nothing."""
    out = tmp_path / "d.zarr.zip"
    with pytest.raises(AgrumiError, match="position std up to"):
        run_export([quick_session], out, "umi", ExportOptions(max_pos_std_m=1e-5))
    assert not out.exists()


def test_export_names_the_missing_stage(quick_session, tmp_path):
    """No trajectory: the error names agrumi track; no segments: agrumi segment.
    The CLI prints one line and writes nothing."""
    from typer.testing import CliRunner

    from agrumi.cli import app

    s = tmp_path / "s"
    shutil.copytree(quick_session, s, ignore=shutil.ignore_patterns("umi", "figures", "*.png"))
    # an incomplete task is dropped, and the report says so
    seg = io.read_json(s / "output/segments.json")
    seg["tasks"][0]["complete"] = False
    io.write_json(s / "output/segments.json", seg)
    r = run_export([s], tmp_path / "c.zarr.zip", options=ExportOptions(out_res=(32, 32)))
    assert r.episodes == len(seg["tasks"]) - 1 and r.usage[0].dropped[0][0] == 0
    assert "incomplete" in r.usage[0].dropped[0][1] and 0 < r.used_ratio < 1
    (s / "output/tcp_trajectory.tum").unlink()
    with pytest.raises(AgrumiError, match="agrumi track"):
        run_export([s], tmp_path / "a.zarr.zip")
    (s / "output/segments.json").unlink()
    r = CliRunner().invoke(app, ["export", str(s), "-o", str(tmp_path / "b.zarr.zip"), "--quiet"])
    assert r.exit_code == 1 and "agrumi segment" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "b.zarr.zip").exists() and not (tmp_path / "a.zarr.zip").exists()
    # an output onto an input is refused before anything is written
    with pytest.raises(AgrumiError, match="overwrite an input"):
        run_export([quick_session], quick_session / "onboard/video.mp4")


def test_inpaint_tag_covers_the_tag_with_its_surroundings():
    """A black square on grey is painted grey, and nothing far from it changes."""
    img = np.full((100, 100, 3), 120, np.uint8)
    img[40:60, 40:60] = 0
    corners = np.array([[40, 40], [60, 40], [60, 60], [40, 60]], float)
    out = inpaint_tag(img.copy(), corners)
    assert np.all(out[40:60, 40:60] == 120) and np.array_equal(out[:20], img[:20])


def test_mirror_swap_and_mask_change_only_the_mirrors(quick_session):
    """With mirror 'mask' the mirror regions are black; 'swap' changes them and
    leaves the centre of the image as 'keep' has it."""
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (720, 960, 3), np.uint8)
    keep = episode_image(frame, [], [], ExportOptions())
    masked = episode_image(frame, [], [], ExportOptions(mirror="mask"))
    swap = episode_image(frame, [], [], ExportOptions(mirror="swap"))
    changed = np.any(masked != keep, axis=2)
    assert 0.01 < changed.mean() < 0.3
    assert np.array_equal(swap[100:120, 100:120], keep[100:120, 100:120])
    assert np.any(swap[changed] != keep[changed])
