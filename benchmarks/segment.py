"""The whole ``agrumi segment`` command against decoding alone, and UMI's approach.

- Whole command: ``agrumi segment COPY -q`` in a subprocess, from process
  start to exit (imports, the detection of the demo and of the gripper-
  calibration clip, the optical flow, the outputs and the figure), on a copy
  of the session.
- Floor: decoding every frame the command decodes (the demo and the
  calibration clip) with PyAV in this process, FFmpeg's threads on every core
  (``thread_type AUTO``), each frame's luma plane taken as a numpy array (a
  view of the decoder's buffer: no colour conversion, no copy). No command
  that reads every frame can be faster than this.
- UMI baseline (its scripts/detect_aruco.py loop, in one process): every frame
  decoded by PyAV and converted to RGB, ArucoDetector over the whole image at
  full resolution, each marker's pose from cv2.fisheye.undistortPoints and
  solvePnP. It is timed, and its finger detections are what the command must
  keep (share kept, and the largest corner difference).

The floor and the command run alternately, ``--repeat`` times each; reported:
medians and the median of the per-repeat ratios (the machine's load changes
both alike), then accuracy against the session's ground truth.

    python benchmarks/segment.py [SESSION] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np

from agrumi.config import load_session
from agrumi.io import read_tag_detection_pkl
from agrumi.markers import aruco_dictionary, aruco_object_corners, detect_aruco
from agrumi.sim.session import simulate
from agrumi.video import VideoReader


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


def decode_floor(videos: list[Path]) -> tuple[float, int]:
    """(wall s, frames): every frame decoded, FFmpeg's threads on every core,
    the luma plane as an array (no conversion)."""
    t0, n = time.perf_counter(), 0
    for v in videos:
        with av.open(str(v)) as c:
            st = c.streams.video[0]
            st.thread_type = "AUTO"
            for frame in c.decode(st):
                y = frame.planes[0]
                np.frombuffer(y, np.uint8)
                n += 1
    return time.perf_counter() - t0, n


def whole_command(session: Path) -> float:
    """Wall time of ``agrumi segment SESSION -q`` from process start to exit."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "agrumi", "segment", str(session), "-q"], check=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        src = a.session or simulate(Path(tmp) / "paper", "paper", seed=0).path
        root = Path(tmp) / "copy"  # the command writes output/: not into the caller's session
        shutil.copytree(src, root, ignore=shutil.ignore_patterns("output"))
        s = load_session(root)
        g = s.config.gripper
        ids = {g.left_finger.id: g.left_finger.size_m, g.right_finger.id: g.right_finger.size_m, s.config.storage_marker.id: s.config.storage_marker.size_m}
        videos = [s.path(s.config.onboard.video)] + ([s.path(s.config.onboard.gripper_calibration)] if s.config.onboard.gripper_calibration else [])
        floors, commands = [], []
        for _ in range(a.repeat):
            td, n = decode_floor(videos)
            floors.append(td)
            commands.append(whole_command(root))
        ratios = [c / f for c, f in zip(commands, floors)]
        t0 = time.perf_counter()
        base = umi_baseline(s, videos[0], ids)
        tb = time.perf_counter() - t0
        ours = [f["tag_dict"] for f in read_tag_detection_pkl(root / "output/tag_detection.pkl")]
        kept, cdiff = compare(base, ours, (g.left_finger.id, g.right_finger.id))
        load = os.getloadavg()[0]
        print(f"# agrumi segment, whole command ({len(os.sched_getaffinity(0))} cores, OpenCV {cv2.__version__}, load average {load:.1f} at the end)\n")
        print(f"videos: {', '.join(f'{v.name}' for v in videos)}; {n} frames decoded by the command and by the floor\n")
        print("| repeat | decoding alone (s) | whole command (s) | ratio |")
        print("|---|---|---|---|")
        for i, (f, c) in enumerate(zip(floors, commands)):
            print(f"| {i + 1} | {f:.2f} | {c:.2f} | {c / f:.2f}x |")
        print(f"| median | {statistics.median(floors):.2f} | {statistics.median(commands):.2f} | {statistics.median(ratios):.2f}x |")
        print(f"\nUMI baseline on the demo (one run, detection only, no outputs): {tb:.2f} s ({len(base) / tb:.1f} frames/s); "
              f"finger detections kept: {kept:.2%}; largest finger-corner difference: {cdiff:.3f} px\n")
        sys.stdout.flush()
        accuracy(root)


def accuracy(root: Path) -> None:
    """The command's outputs (output/) against the session's ground truth."""
    from agrumi.io import read_csv, read_json, read_tum

    tasks = read_json(root / "output/segments.json")["tasks"]
    gt = read_json(root / "groundtruth/events.json")["tasks"]
    sig = read_csv(root / "output/signals.csv", ["width_m", "storage_distance_m"])
    w_true = read_csv(root / "groundtruth/gripper_width.csv", ["width_m"])["width_m"]
    _, xyz, _ = read_tum(root / "groundtruth/trajectory.tum")
    st = np.asarray(read_json(root / "groundtruth/imu.json")["T_world_storage"])[:3, 3]
    d_true = np.linalg.norm(xyz - st, axis=1)
    ok, okd = np.isfinite(sig["width_m"]), np.isfinite(sig["storage_distance_m"])
    pairs = list(zip(tasks, gt))
    print("| tasks found / true | start errors (frames) | end errors (frames) | width error, median (mm) | storage distance error, median (mm) | frames with a storage distance |")
    print("|---|---|---|---|---|---|")
    print(f"| {len(tasks)} / {len(gt)} | {', '.join(str(f['start_frame'] - t['start_frame']) for f, t in pairs)} | "
          f"{', '.join(str(f['end_frame'] - t['end_frame']) for f, t in pairs)} | {np.median(np.abs(sig['width_m'][ok] - w_true[ok])) * 1e3:.2f} | "
          f"{np.median(np.abs(sig['storage_distance_m'][okd] - d_true[okd])) * 1e3:.2f} | {okd.sum()} |")


if __name__ == "__main__":
    main()
