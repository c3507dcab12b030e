"""Marker detection speed of ``agrumi segment`` against UMI's approach.

Baseline (UMI's scripts/detect_aruco.py, in one process): every frame decoded
by PyAV, ArucoDetector over the whole image at full resolution, each marker's
pose from cv2.fisheye.undistortPoints and solvePnP. agrumi: TrackingDetector
(windows around the last sightings, coarse-to-fine for lost markers, a full
search every 120 frames) on both cores, poses from bearing vectors.

Both run in the same process on the same video; figures are medians of
``--repeat`` runs. Also reported: the share of the baseline's finger-marker
detections agrumi keeps, their corner agreement, and frames/s on the same
video upscaled to 2704x2028 (the GoPro's 2.7K), and decoding alone on both
cores: no detector that reads every frame can beat the baseline by more than
the baseline's time over that.

    python benchmarks/segment.py [SESSION] [--repeat 3] [--frames-2k7 300]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import av
import cv2
import numpy as np
from common import timed

from agrumi.config import load_session
from agrumi.markers import aruco_dictionary, aruco_object_corners, detect_aruco
from agrumi.segment import detect_video
from agrumi.sim.session import simulate
from agrumi.video import VideoReader, VideoWriter


def umi_baseline(session, video: Path, ids: dict[int, float]) -> list[dict]:
    """UMI's detect_aruco.py loop: decode, detect on the whole frame, fisheye
    undistortPoints + PnP per marker."""
    with VideoReader(video) as r:
        cam = session.onboard_camera(r.width, r.height)
    # UMI's detect_localize_aruco_tags: OpenCV's default parameters plus
    # sub-pixel refinement, on the RGB frame
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(aruco_dictionary(session.config.gripper.dictionary), params)
    out = []
    with av.open(str(video)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"  # as UMI: FFmpeg on every core
        for frame in c.decode(s):
            img = frame.to_ndarray(format="rgb24")
            tags = {}
            for mid, corners in detect_aruco(det, img).items():
                if mid not in ids:
                    continue
                und = cv2.fisheye.undistortPoints(corners.reshape(-1, 1, 2), cam.K, cam.D, P=cam.K)
                _, rvec, tvec = cv2.solvePnP(aruco_object_corners(ids[mid]), und, cam.K, np.zeros(5), flags=cv2.SOLVEPNP_IPPE_SQUARE)
                tags[mid] = {"rvec": rvec.ravel(), "tvec": tvec.ravel(), "corners": corners}
            out.append(tags)
    return out


def compare(base: list[dict], ours: list[dict], finger_ids) -> tuple[float, float]:
    kept = total = 0
    errs = []
    for b, o in zip(base, ours):
        for mid in finger_ids:
            if mid in b:
                total += 1
                if mid in o:
                    kept += 1
                    errs.append(np.abs(b[mid]["corners"] - o[mid]["corners"]).max())
    return kept / max(total, 1), float(np.max(errs)) if errs else float("nan")


def _decode_range(video: Path, index, start: int, stop: int) -> int:
    with VideoReader(video) as r:
        return sum(1 for _ in r.frame_range(start, stop, index, gray=True, threads=1))


def decode_only(video: Path, one_thread: bool = False) -> int:
    """The floor under any detector that reads every frame: decoding alone, split
    at keyframes over both cores exactly as agrumi's detection splits it (or on
    one thread: what the two cores add to decoding)."""
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    workers = len(os.sched_getaffinity(0))
    if one_thread:
        with VideoReader(video) as r:
            return sum(1 for _ in r.frames(gray=True, threads=1))
    with VideoReader(video) as r:
        index = r.index()
        if len(index.chunks(workers)) == 1:  # one GOP: FFmpeg's own threads, as agrumi does then
            return sum(1 for _ in r.frames(gray=True, threads=0))
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        return sum(pool.map(_decode_range, *zip(*[(video, index, a, b) for a, b in index.chunks(workers)])))


def upscaled(video: Path, out: Path, n: int, size=(2704, 2028)) -> Path:
    with VideoReader(video) as r, VideoWriter(out, *size, r.fps) as w:
        for i, f in enumerate(r.frames()):
            if i >= n:
                break
            w.write(cv2.resize(f, size, interpolation=cv2.INTER_CUBIC))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames-2k7", type=int, default=300)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = a.session or simulate(Path(tmp) / "paper", "paper", seed=0).path
        s = load_session(root)
        g = s.config.gripper
        ids = {g.left_finger.id: g.left_finger.size_m, g.right_finger.id: g.right_finger.size_m, s.config.storage_marker.id: s.config.storage_marker.size_m}
        fingers = (g.left_finger.id, g.right_finger.id)
        noop = lambda *x: None  # noqa: E731
        videos = [("paper", s.path(s.config.onboard.video))]
        videos.append(("upscaled", upscaled(videos[0][1], Path(tmp) / "v2k7.mp4", a.frames_2k7)))
        print(f"# segment detection benchmark ({len(__import__('os').sched_getaffinity(0))} cores, OpenCV {cv2.__version__}), median of {a.repeat}\n")
        print("| video | frames | UMI baseline (s) | agrumi (s) | speed-up | baseline frames/s | agrumi frames/s | finger detections kept "
              "| max corner diff (px) | decoding alone, both cores (s) | ceiling: baseline / decoding | decoding alone, one thread (s) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for name, video in videos:
            tb, base = timed(lambda v=video: umi_baseline(s, v, ids), a.repeat)
            to, ours = timed(lambda v=video: detect_video(s, v, ids, "x", noop).tag_dicts, a.repeat)
            td, nd = timed(lambda v=video: decode_only(v), a.repeat)
            t1, n1 = timed(lambda v=video: decode_only(v, one_thread=True), a.repeat)
            assert nd == n1 == len(base), (nd, n1, len(base))
            kept, cdiff = compare(base, ours, fingers)
            n = len(base)
            with VideoReader(video) as r:
                res = f"{r.width}x{r.height}"
            print(f"| {name} {res} | {n} | {tb:.2f} | {to:.2f} | {tb / to:.2f}x | {n / tb:.1f} | {n / to:.1f} | {kept:.2%} | {cdiff:.3f} | {td:.2f} | {tb / td:.2f}x | {t1:.2f} |")
            sys.stdout.flush()
        accuracy(root)


def accuracy(root: Path) -> None:
    """run_segment on the session against its ground truth."""
    from agrumi.io import read_csv, read_json, read_tum
    from agrumi.segment import run_segment

    r = run_segment(root)
    gt = read_json(root / "groundtruth/events.json")["tasks"]
    sig = read_csv(root / "output/signals.csv", ["width_m", "storage_distance_m"])
    w_true = read_csv(root / "groundtruth/gripper_width.csv", ["width_m"])["width_m"]
    _, xyz, _ = read_tum(root / "groundtruth/trajectory.tum")
    st = np.asarray(read_json(root / "groundtruth/imu.json")["T_world_storage"])[:3, 3]
    d_true = np.linalg.norm(xyz - st, axis=1)
    ok, okd = np.isfinite(sig["width_m"]), np.isfinite(sig["storage_distance_m"])
    pairs = list(zip(r.tasks, gt))
    print("\n| tasks found / true | max start error (frames) | max end error (frames) | width error, median (mm) | storage distance error, median (mm) |")
    print("|---|---|---|---|---|")
    print(f"| {len(r.tasks)} / {len(gt)} | {max(abs(f.start_frame - t['start_frame']) for f, t in pairs)} | "
          f"{max(abs(f.end_frame - t['end_frame']) for f, t in pairs)} | {np.median(np.abs(sig['width_m'][ok] - w_true[ok])) * 1e3:.2f} | "
          f"{np.median(np.abs(sig['storage_distance_m'][okd] - d_true[okd])) * 1e3:.2f} |")


if __name__ == "__main__":
    main()
