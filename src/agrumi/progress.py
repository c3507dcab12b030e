"""Progress reporting without printing: library functions take a callback.

``progress(label, done, total)`` is called as work advances; the CLI turns it
into rich progress bars, and tests or notebooks pass nothing.
"""

from __future__ import annotations

from typing import Callable

ProgressFn = Callable[[str, int, int], None]


def no_progress(label: str, done: int, total: int) -> None:
    """The default: report nothing."""
