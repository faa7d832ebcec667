"""Housekeeping of the database, one thread per service process: the lease sweep (fail
pending trials whose worker stopped sending heartbeats) and the pruning of old
idempotency keys. The application's lifespan starts it and stops it.

Every replica runs one; they coordinate through the database: an expiry is one UPDATE
under the study's write lock, so two sweeps never both expire a trial.
"""

from __future__ import annotations

import logging
import threading
import time

from gmmbo.service.errors import GmmboError
from gmmbo.service.settings import Settings
from gmmbo.service.storage import Storage

__all__ = ["JOIN_SECONDS", "Maintenance", "sweep_interval"]

logger = logging.getLogger("gmmbo.maintenance")

#: Sweeps per lease, so that a trial is failed at most a quarter of a lease late when no
#: request touches its study ...
SWEEPS_PER_LEASE = 4
#: ... but at least this often and at most every 30 s; and keys are pruned at most every
#: 10 minutes.
SWEEP_INTERVAL_BOUNDS = (0.05, 30.0)
PRUNE_INTERVAL_SECONDS = 600.0
#: How long a shutdown waits for a sweep to finish its transaction.
JOIN_SECONDS = 10.0


def sweep_interval(settings: Settings) -> tuple[float, float]:
    """Seconds between the thread's ticks, and between two prunings of keys."""
    prune_every = min(settings.idempotency_key_retention_seconds / 4, PRUNE_INTERVAL_SECONDS)
    tick = prune_every
    if settings.trial_lease_seconds is not None:
        low, high = SWEEP_INTERVAL_BOUNDS
        tick = min(
            prune_every, max(low, min(settings.trial_lease_seconds / SWEEPS_PER_LEASE, high))
        )
    return tick, prune_every


class Maintenance:
    """The housekeeping thread over ``storage`` (``start``, then ``close``)."""

    def __init__(self, storage: Storage, settings: Settings) -> None:
        self.storage = storage
        self.settings = settings
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gmmbo-maintenance", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Stop the thread; a sweep in progress finishes its transaction first."""
        self._stopping.set()
        if not self._thread.is_alive():
            return
        # A sweep stuck on an unreachable database must not hold up a shutdown: the thread
        # is a daemon, and the next start's sweep redoes its work.
        self._thread.join(timeout=JOIN_SECONDS)
        if self._thread.is_alive():
            logger.warning("the lease sweep did not stop in time; leaving it behind")

    def _run(self) -> None:
        tick, prune_every = sweep_interval(self.settings)
        next_prune = time.monotonic()
        while True:
            try:
                if self.settings.trial_lease_seconds is not None:
                    for trial in self.storage.expire_trials():
                        logger.info(
                            "trial lease expired",
                            extra={"study_id": trial.study_id, "trial": trial.number},
                        )
                if time.monotonic() >= next_prune:
                    self.storage.prune_idempotency_keys()
                    next_prune = time.monotonic() + prune_every
            except GmmboError as exc:  # the database is unavailable: try on the next tick
                logger.warning("maintenance failed: %s", exc)
            except Exception:
                logger.exception("maintenance failed")
            if self._stopping.wait(tick):
                return
