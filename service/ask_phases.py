"""Where an ask's time goes: the phases of the computation that served it.

The asks that wait on a study while it computes are served together by its next
computation (``gmmbo.service.operations``). One ask's latency is then the time it waited
behind earlier computations (``queue``) and the part of its own computation's phases that
fell between its arrival and its answer:

* ``read``: the study's snapshot (or trial states) and lease expiry;
* ``preparation``: waiting for a background preparation of the study's suggestions;
* ``model``: getting the GP (``ModelWay``: cached, carried, awaited or fitted), the failure
  model and the other outcomes' GPs;
* ``suggest``: the acquisition search (``bo.batch.suggest_batch``);
* ``insert``: storing the trials;
* ``other``: the rest (locks, bookkeeping).

An ask's phases add up to its latency in ``StudyOperations.ask``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

from gmmbo.service.model_cache import AskModel, ModelWay

AskPhase = Literal["queue", "read", "preparation", "model", "suggest", "insert", "other"]
#: Every phase, in the order an ask meets them.
ASK_PHASES: tuple[AskPhase, ...] = (
    "queue",
    "read",
    "preparation",
    "model",
    "suggest",
    "insert",
    "other",
)


@dataclass
class AskComputation:
    """One computation serving a study's waiting asks: its timed phases, as intervals of
    ``time.perf_counter()``, and how it got its GP (and how far the fits lagged then)."""

    study_id: str
    started: float = field(default_factory=time.perf_counter)
    intervals: list[tuple[AskPhase, float, float]] = field(default_factory=list)
    model_ways: list[ModelWay] = field(default_factory=list)
    #: The observations the study's newest fit had not seen when each GP was got.
    fit_lags: list[int | None] = field(default_factory=list)
    attempts: int = 0
    asks: int = 0

    def got(self, asked: AskModel) -> None:
        """Record how a GP was got."""
        self.model_ways.append(asked.way)
        self.fit_lags.append(asked.lag)

    @contextlib.contextmanager
    def phase(self, name: AskPhase) -> Iterator[None]:
        """Time the block as ``name``."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.intervals.append((name, start, time.perf_counter()))

    def seconds(self) -> dict[AskPhase, float]:
        """The computation's own seconds by phase (wall time, summed over its attempts)."""
        totals: dict[AskPhase, float] = {}
        for name, start, end in self.intervals:
            totals[name] = totals.get(name, 0.0) + end - start
        return totals

    def breakdown(self, arrived: float, answered: float) -> dict[AskPhase, float]:
        """One ask's seconds by phase (every phase of ``ASK_PHASES``; they sum to
        ``answered - arrived``): its wait before this computation started, and the parts of
        the computation's phases between its arrival and its answer."""
        out: dict[AskPhase, float] = dict.fromkeys(ASK_PHASES, 0.0)
        out["queue"] = max(0.0, min(self.started, answered) - arrived)
        for name, start, end in self.intervals:
            out[name] += max(0.0, min(end, answered) - max(start, arrived))
        out["other"] = max(0.0, answered - arrived - sum(out.values()))
        return out


@dataclass(frozen=True)
class AskTiming:
    """One ask served by a computation: where its time went, and how the GP was got (the
    computation's last way, ``None`` for an initial-design or prepared ask)."""

    study_id: str
    source: str | None
    phases: dict[AskPhase, float]
    model_way: ModelWay | None
