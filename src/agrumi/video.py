"""Video reading and writing with PyAV. Frames are RGB ``uint8`` arrays (H, W, 3)."""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from .errors import FormatError
from .io import atomic_path


def _rate(fps: float) -> Fraction:
    # 59.94 and 29.97 are 60000/1001 and 30000/1001 on real cameras.
    return Fraction(fps).limit_denominator(1001)


class VideoWriter:
    """H.264 MP4 writer. The file appears under its name only when ``close()``
    succeeds (it is written to a temporary path and renamed)."""

    def __init__(self, path: str | Path, width: int, height: int, fps: float, crf: int = 18, preset: str = "superfast",
                 codec: str = "libx264", gop: int | None = None, faststart: bool = False):
        self._atomic = atomic_path(path)
        tmp = self._atomic.__enter__()
        self._container = av.open(str(tmp), mode="w", format="mp4", options={"movflags": "faststart"} if faststart else {})
        self._stream = self._container.add_stream(codec, rate=_rate(fps))
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = "yuv420p"
        if gop is not None:
            self._stream.codec_context.gop_size = gop
        # One encoder thread keeps the bitstream identical run to run; the
        # renderer already keeps both cores busy.
        self._stream.codec_context.thread_count = 1
        self._stream.options = {"crf": str(crf), "preset": str(preset)}
        self.frames_written = 0

    def write(self, rgb: np.ndarray) -> None:
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames_written += 1

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        self._atomic.__exit__(None, None, None)

    def abort(self) -> None:
        try:
            self._container.close()
        finally:
            self._atomic.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


@dataclass(frozen=True)
class FrameIndex:
    """pts of every frame in presentation order, and the positions of keyframes."""

    pts: np.ndarray
    keyframes: np.ndarray

    def chunks(self, n: int) -> list[tuple[int, int]]:
        """Up to ``n`` ranges [start, stop) of about equal length that each start at
        a keyframe, so each can be decoded on its own (in parallel)."""
        total = len(self.pts)
        if n <= 1 or len(self.keyframes) < 2 or len(np.unique(self.pts)) != total:
            return [(0, total)]
        starts = {0}
        for j in range(1, n):
            k = self.keyframes[np.argmin(np.abs(self.keyframes - j * total / n))]
            starts.add(int(k))
        s = sorted(starts)
        return list(zip(s, s[1:] + [total]))


class VideoReader:
    """Sequential reader: ``fps``, ``width``, ``height``, ``n_frames`` and frames."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise FormatError(f"{self.path}: video file not found")
        try:
            self._container = av.open(str(self.path))
            self._stream = next(s for s in self._container.streams if s.type == "video")
        except StopIteration:
            raise FormatError(f"{self.path}: no video stream in the file") from None
        except av.FFmpegError as e:
            raise FormatError(f"{self.path}: not a readable video ({e})") from None
        self.fps = float(self._stream.average_rate or self._stream.guessed_rate)
        self.width = self._stream.codec_context.width
        self.height = self._stream.codec_context.height
        self.n_frames = self._stream.frames

    def frames(self, gray: bool = False, threads: int = 0) -> Iterator[np.ndarray]:
        """Frames in presentation order: RGB (H, W, 3), or with ``gray`` the luma
        plane (H, W), which is what marker detection needs and costs no conversion.
        ``threads`` = 0 lets FFmpeg decode on every core."""
        for _, frame in self._decode(gray, threads):
            yield frame

    def _decode(self, gray: bool, threads: int) -> Iterator[tuple[int | None, np.ndarray]]:
        if not self._stream.codec_context.is_open:  # set once: FFmpeg fixes it when the decoder opens
            if threads == 1:
                self._stream.thread_type = "NONE"
            else:
                self._stream.thread_type = "AUTO"
                self._stream.thread_count = threads
        try:
            for frame in self._container.decode(self._stream):
                if gray and frame.format.name in ("yuv420p", "yuvj420p", "yuv422p", "yuv444p", "nv12"):
                    y = frame.planes[0]
                    img = np.frombuffer(y, np.uint8).reshape(y.height, y.line_size)[:, : y.width]
                elif gray:
                    img = frame.to_ndarray(format="gray")
                else:
                    img = frame.to_ndarray(format="rgb24")
                yield frame.pts, img
        except av.FFmpegError as e:
            raise FormatError(f"{self.path}: decoding failed ({e})") from None

    def frame_range(self, start: int, stop: int, index: "FrameIndex", gray: bool = False, threads: int = 0) -> Iterator[np.ndarray]:
        """Frames ``start`` to ``stop - 1`` (presentation order), decoding from the
        keyframe at or before ``start``: ``start`` must be one of ``index.keyframes``."""
        first, end = index.pts[start], index.pts[stop] if stop < len(index.pts) else None
        if start > 0:
            self._container.seek(int(first), stream=self._stream, backward=True, any_frame=False)
        for pts, img in self._decode(gray, threads):
            if pts is None or pts < first:
                continue  # leading frames of an open GOP belong to the range before
            if end is not None and pts >= end:
                return
            yield img

    def frames_reversed(self, gray: bool = False, threads: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        """(frame number, frame) from the last frame to the first. Decoded one
        keyframe range at a time, last range first, so it holds one range's
        frames (a GoP), never the whole video. Frame numbers are presentation
        order, as ``frames()`` counts them."""
        index = self.index()
        total = len(index.pts)
        if len(np.unique(index.pts)) != total:
            raise FormatError(f"{self.path}: frames share a timestamp; cannot be read backwards")
        starts = sorted({0, *(int(k) for k in index.keyframes)})
        for start, stop in reversed(list(zip(starts, starts[1:] + [total]))):
            # copies: the decoder reuses its buffers
            if start == 0:
                self._container.seek(0)  # frame_range seeks only to later keyframes
            frames = [np.array(f) for f in self.frame_range(start, stop, index, gray, threads)]
            if len(frames) != stop - start:
                raise FormatError(f"{self.path}: frames {start}-{stop - 1} decoded to {len(frames)} frames, "
                                  f"expected {stop - start}")
            for k in range(len(frames) - 1, -1, -1):
                yield start + k, frames[k]
                frames[k] = None  # let each frame go once given

    def index(self) -> "FrameIndex":
        """Every frame's pts and which frames are keyframes, from the packets alone
        (no decoding)."""
        pts, keys = [], []
        for packet in self._container.demux(self._stream):
            if packet.pts is not None:
                pts.append(packet.pts)
                keys.append(packet.is_keyframe)
        self._container.seek(0)
        order = np.argsort(pts, kind="stable")
        p = np.asarray(pts, np.int64)[order]
        k = np.flatnonzero(np.asarray(keys, bool)[order])
        return FrameIndex(p, k)

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
