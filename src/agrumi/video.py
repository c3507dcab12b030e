"""Video reading and writing with PyAV. Frames are RGB ``uint8`` arrays (H, W, 3)."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path
from typing import Iterator

import av
import numpy as np

from .errors import FormatError
from .formats import atomic_path


def _rate(fps: float) -> Fraction:
    # 59.94 and 29.97 are 60000/1001 and 30000/1001 on real cameras.
    return Fraction(fps).limit_denominator(1001)


class VideoWriter:
    """H.264 MP4 writer. The file appears under its name only when ``close()``
    succeeds (it is written to a temporary path and renamed)."""

    def __init__(self, path: str | Path, width: int, height: int, fps: float, crf: int = 18, preset: str = "superfast"):
        self._atomic = atomic_path(path)
        tmp = self._atomic.__enter__()
        self._container = av.open(str(tmp), mode="w", format="mp4")
        self._stream = self._container.add_stream("libx264", rate=_rate(fps))
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = "yuv420p"
        # One encoder thread keeps the bitstream identical run to run; the
        # renderer already keeps both cores busy.
        self._stream.codec_context.thread_count = 1
        self._stream.options = {"crf": str(crf), "preset": preset}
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

    def frames(self, gray: bool = False) -> Iterator[np.ndarray]:
        """Frames in decode order: RGB (H, W, 3), or with ``gray`` the luma plane
        (H, W), which is what marker detection needs and costs no conversion."""
        self._stream.thread_type = "AUTO"  # let FFmpeg decode on every core
        try:
            for frame in self._container.decode(self._stream):
                if gray and frame.format.name in ("yuv420p", "yuvj420p", "yuv422p", "yuv444p", "nv12"):
                    y = frame.planes[0]
                    yield np.frombuffer(y, np.uint8).reshape(y.height, y.line_size)[:, : y.width]
                elif gray:
                    yield frame.to_ndarray(format="gray")
                else:
                    yield frame.to_ndarray(format="rgb24")
        except av.FFmpegError as e:
            raise FormatError(f"{self.path}: decoding failed ({e})") from None

    def close(self) -> None:
        self._container.close()

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
