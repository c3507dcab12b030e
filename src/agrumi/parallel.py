"""Worker processes for frame-parallel work (rendering, marker detection).

Forked, not spawned: a spawned child re-imports the caller's main script,
which breaks any user script without an ``if __name__ == "__main__"`` guard,
and pays the imports again. The parent drops OpenCV to one thread while it
forks, so no child inherits a thread pool whose threads it lacks; the workers
fill the cores instead.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator
from contextlib import contextmanager

import cv2


@contextmanager
def fork_context() -> Iterator[mp.context.BaseContext]:
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield mp.get_context("fork")
    finally:
        cv2.setNumThreads(threads)
