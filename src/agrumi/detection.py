"""Marker detection over whole videos, on every core.

Each video is cut at keyframes into ranges; spawned worker processes each decode a
range on one thread and track markers through it (``markers.TrackingDetector``)
or search every whole frame (``tracker=None``, UMI's way). Separate processes,
not threads: the decoder and the per-marker Python work then never wait on
each other or on the GIL. With a camera and marker sizes, workers also compute
each marker's pose (``markers.marker_pose``), so per frame the result is UMI's
``tag_dict``; without, it is ``{id: {"corners": (4,2)}}``.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import AgrumiError
from .flow import RotationTracker
from .markers import (
    TrackingDetector,
    aruco_cells,
    aruco_detector,
    detect_aruco,
    marker_pose,
    refine_corners_by_edges,
)
from .progress import ProgressFn, no_progress
from .video import FrameIndex, VideoReader


@dataclass(frozen=True)
class MarkerJob:
    """One video to detect markers in (picklable: it goes to the workers)."""

    video: Path
    dictionary: str
    ids: frozenset[int]
    camera: object | None = None  # with ``sizes``: poses too
    sizes: dict[int, float] | None = None
    mask: np.ndarray | None = None  # uint8, 255 = ignore
    tracker: dict | None = field(default_factory=dict)  # TrackingDetector options; None = full search
    edge_refine: bool = False  # corners from the edges (markers.refine_corners_by_edges), for small markers
    rotation: bool = False  # with ``camera``: the camera's frame-to-frame rotation too (flow.RotationTracker)
    fixed_box: np.ndarray | None = None  # for the rotation: what moves with the camera (flow.gripper_box)


@dataclass
class Detections:
    """Per frame of one video: its time on the video's clock (s) and its tag_dict."""

    times: np.ndarray
    tag_dicts: list[dict]
    width: int
    height: int
    fps: float
    #: with ``MarkerJob.rotation``: (N,4) rotation vector from the previous frame
    #: (rad, camera frame) and inlier tracks; NaN where there is none (the
    #: video's first frame, too few tracks)
    rotations: np.ndarray | None = None


def detect_markers(jobs: list[MarkerJob], label: str = "detect", progress: ProgressFn = no_progress,
                   workers: int | None = None) -> list[Detections]:
    """Detections for every frame of every job's video, in the jobs' order."""
    # agrumi run --jobs N gives each session its share of the cores
    workers = workers or int(os.environ.get("AGRUMI_WORKERS") or 0) or len(os.sched_getaffinity(0))
    metas, units = [], []
    for k, job in enumerate(jobs):
        with VideoReader(job.video) as r:
            metas.append((r.index(), r.fps, r.width, r.height))
    total = sum(len(m[0].pts) for m in metas)
    for k, (index, *_rest) in enumerate(metas):
        # ranges in proportion to the video's length, so the workers finish together
        n_chunks = max(1, round(workers * len(index.pts) / max(total, 1)))
        units += [(k, a, b) for a, b in index.chunks(n_chunks)]
    if len(units) == 1 or workers == 1:
        results, done = [], 0
        for k, a, b in units:
            base = done
            # one range alone: FFmpeg's threads decode it on every core
            results.append(_detect_range(jobs[k], metas[k][0], a, b, lambda i, base=base: progress(label, base + i, total), threads=0))
            done += b - a
    else:
        # Processes, not threads: with threads the per-marker Python work and
        # the GIL cost a third of the speed. Spawned, not forked: by now the
        # process has run FFmpeg, OpenCV and AprilTag threads, and a fork of a
        # threaded process aborted in the test suite. The cost is the workers'
        # imports (~0.6 s) and that a script calling this needs the usual
        # ``if __name__ == "__main__":`` guard (Python's rule for spawn).
        # Starting the pool before a stage loads its session and hashes its
        # inputs, so that the workers' start-up runs beside the stage's, was
        # tried and not kept (by hand, 2026-12-24, localize on a paper session,
        # 8 runs of each alternated: median 7.25 s against 7.04 s): on 2 cores
        # the start-ups compete for the same cores.
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(min(workers, len(units)), mp_context=ctx, initializer=_init_worker,
                                 initargs=(counts := ctx.Array("i", len(units), lock=False),)) as pool:
            futures = [pool.submit(_detect_unit, jobs[k], metas[k][0], u, a, b) for u, (k, a, b) in enumerate(units)]
            while not all(f.done() for f in futures):
                progress(label, sum(counts), total)
                wait(futures, timeout=0.25)
            try:
                results = [f.result() for f in futures]
            except BrokenProcessPool:
                raise AgrumiError("marker detection: a worker process stopped before it started its work; a script that calls "
                                  "agrumi must run it under 'if __name__ == \"__main__\":' (worker processes import the script)") from None
    progress(label, total, total)
    out = []
    for k, (index, fps, w, h) in enumerate(metas):
        mine = [res for (j, _, _), res in zip(units, results) if j == k]
        tag_dicts = [t for tags, _, _ in mine for t in tags]
        rot = None
        if jobs[k].rotation:
            parts = [x.copy() for _, x, _ in mine]
            # a range's first rotation (into its keyframe) is the one the range
            # before measured on its extra frame
            for part, (_, _, edge) in zip(parts[1:], mine[:-1]):
                if edge is not None and len(part):
                    part[0] = edge
            rot = np.concatenate(parts)
        out.append(Detections(np.arange(len(tag_dicts)) / fps, tag_dicts, w, h, fps, rot))
    return out


_COUNTS = None  # per-unit count of frames done, shared with the parent


def _init_worker(counts) -> None:
    global _COUNTS
    _COUNTS = counts
    cv2.setNumThreads(1)  # one core per worker


def _detect_unit(job: MarkerJob, index: FrameIndex, u: int, start: int, stop: int) -> tuple[list[dict], np.ndarray, np.ndarray | None]:
    def report(i: int) -> None:
        _COUNTS[u] = i

    return _detect_range(job, index, start, stop, report, threads=1)  # the workers fill the cores


def _detect_range(job: MarkerJob, index: FrameIndex, start: int, stop: int, report, threads: int = 1) -> tuple[list[dict], np.ndarray, np.ndarray | None]:
    """The range's tag_dicts, rotations ((n,4), the first NaN) and, when a range
    follows, the rotation into its first frame (else None).

    The outputs must not depend on how the video was cut into ranges: the
    trackers restart at every keyframe (a range starts at one), and the range
    before decodes one frame past its end for the rotation into the next
    range's first frame, which needs the frame before it."""
    if job.tracker is not None:
        finder = TrackingDetector(job.dictionary, set(job.ids), **job.tracker)
    else:
        full = aruco_detector(job.dictionary)
        finder = lambda g: {k: v for k, v in detect_aruco(full, g).items() if k in job.ids}  # noqa: E731
    keep = None if job.mask is None else cv2.bitwise_not(job.mask)
    rotation = RotationTracker(job.camera, job.mask, job.fixed_box) if job.rotation else None
    out: list[dict] = []
    rot: list[np.ndarray] = []
    keyframes = set(index.keyframes.tolist())
    end = stop + 1 if rotation is not None and stop < len(index.pts) else stop
    edge = None
    with VideoReader(job.video) as r:
        for i, gray in enumerate(r.frame_range(start, end, index, gray=True, threads=threads), start):
            restart = i in keyframes
            if i == stop:  # the next range's first frame: only the rotation into it
                edge = rotation(gray, restart=True)
                break
            if restart and job.tracker is not None:
                finder.restart()
            if rotation is not None:
                rot.append(rotation(gray, restart=restart))
            if keep is not None:
                gray = cv2.bitwise_and(gray, keep)
            tags = {}
            for mid, corners in finder(gray).items():
                if job.edge_refine:
                    corners = refine_corners_by_edges(gray, corners, cells=aruco_cells(job.dictionary))
                if job.sizes is None:
                    tags[mid] = {"corners": corners}
                else:
                    pose = marker_pose(corners, job.sizes[mid], job.camera)
                    if pose is not None:
                        tags[mid] = pose
            out.append(tags)
            if len(out) % 10 == 0:
                report(len(out))
    report(len(out))
    return out, np.array(rot).reshape(-1, 4), edge
