"""Real GP fits held at a gate, so that tests can line other requests up behind one."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from gmmbo.service.bo.selection import ModelState
from gmmbo.service.fitting import FitRunner

#: How long a test waits for a condition (or a held fit for its gate) before failing.
PATIENCE_SECONDS = 300.0


class GatedFits(FitRunner):
    """``FitRunner`` in this thread; a fit on ``held_n`` trials first waits for ``gate``."""

    def __init__(self, held_n: int) -> None:
        super().__init__("thread")
        self.held_n = held_n
        self.gate = threading.Event()
        self.held_calls = 0

    def fit(self, space: Any, kernel: Any, train_x: Any, train_y: Any, **kwargs: Any) -> ModelState:
        if train_x.shape[0] == self.held_n:
            self.held_calls += 1
            assert self.gate.wait(timeout=PATIENCE_SECONDS), "the gate was never opened"
        return super().fit(space, kernel, train_x, train_y, **kwargs)


def wait_until(condition: Callable[[], bool]) -> None:
    """Poll ``condition`` until it holds (fails after ``PATIENCE_SECONDS``)."""
    deadline = time.monotonic() + PATIENCE_SECONDS
    while not condition():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)
