"""SIGTERM as ``KeyboardInterrupt``: how a long-running program that owns a child process
(a ``LocalService``) still stops it, and keeps its files, when it is terminated.

``gmmbo optimize`` and ``benchmarks.search`` both run their searches inside
:func:`sigterm_as_interrupt`; this module imports only the standard library.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

__all__ = ["sigterm_as_interrupt"]


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into ``KeyboardInterrupt`` inside the block (the previous handler comes
    back after it). Outside the main thread, where Python cannot set a handler, the block
    runs unchanged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
