"""Prepared suggestions (issue 13 part 1): a study's next asks computed ahead of time.

While several workers run one study, what they will ask next is known: each worker with a
pending trial will tell it and ask again. So after an ask leaves two or more trials pending,
the service computes that many suggestions on a background thread (at most ``max_lag``;
``gmmbo.service.bo.batch.suggest_batch``: from one acquisition search, each with the
study's pending trials and the earlier prepared ones pending) and keeps them here, in this
process's memory. And after the background refit that a tell starts, a study with nothing
pending (its worker is resetting its robot) gets its next ask computed on exactly its data,
as that ask would compute it. The next asks are then served from them in one read and one
insert: no fit and no acquisition optimisation on the ask's path.

A prepared suggestion is served only if, on the snapshot the ask reads:

1. **Nothing unseen.** Every trial of the study was known when the stock was prepared (any
   status), or was created from this stock. An ask served elsewhere (another replica, or
   the ordinary path here), or an attached trial, makes the stock stale: a suggestion must
   never ignore a pending trial. The stock is served in order, so every policy a served
   suggestion was conditioned on as pending had been stored before it.
2. **Little has finished.** At most ``max_lag`` of the trials it treated as pending have
   finished (told, failed or expired) since: the *tolerance*. Those trials' real values
   replace the believed ones (the GP's posterior mean there, the Kriging believer) only at
   the next computation; until then the GP already knows that those policies were tried.
3. **Several workers.** The study still has pending trials, or nothing finished since. A
   single worker (nothing pending when it asks) always gets a suggestion on exactly its
   data, the one it would have computed itself (prepared after the refit, or computed on
   its ask): sequential BO keeps its quality, and a seeded study its reproducibility.

Several replicas: each prepares for the asks it serves. Rule 1 is checked against the
database snapshot, and the insert checks that no trial was created in between (as every ask
does), so a stock prepared on one replica is never served after another replica's ask.
``max_lag = 0`` turns preparation off.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from gmmbo.client.schema import FittedKernelName, Suggester
from gmmbo.service.bo.suggest import Suggestion
from gmmbo.service.storage import StudySnapshot, StudyStates


@dataclass(frozen=True)
class PreparedItem:
    """One prepared ask's trials: ``count x d`` unit-cube vectors and what made them."""

    x: Tensor
    source: Suggester
    kernel: FittedKernelName | None


@dataclass
class PreparedStock:
    """A study's prepared suggestions, served in order.

    Attributes:
        version: the study's version on the snapshot they were prepared on.
        known: the ids of every trial of that snapshot.
        pending: the ids of the trials pending then (the ones they were conditioned on).
        items: the prepared asks, each conditioned on the ones before it as pending.
        served: the ids of the trials created from the stock so far, in order.
    """

    version: int
    known: frozenset[str]
    pending: frozenset[str]
    items: list[PreparedItem]
    served: list[str] = field(default_factory=list)

    @classmethod
    def from_suggestions(
        cls, snapshot: StudySnapshot, suggestions: list[Suggestion]
    ) -> PreparedStock:
        return cls(
            version=snapshot.study.version,
            known=frozenset(t.id for t in snapshot.trials),
            pending=frozenset(t.id for t in snapshot.trials if t.status == "pending"),
            items=[
                PreparedItem(s.x, s.source, s.model.kernel if s.model is not None else None)
                for s in suggestions
            ],
        )

    def lag(self, snapshot: StudySnapshot | StudyStates) -> int:
        """How many of the trials the stock treated as pending have finished since."""
        return sum(1 for t in snapshot.trials if t.id in self.pending and t.status != "pending")

    def servable(self, snapshot: StudySnapshot | StudyStates, count: int, max_lag: int) -> bool:
        """Whether the next prepared ask may answer an ask for ``count`` trials on
        ``snapshot`` (rules 1-3 of the module's docstring)."""
        if not self.items or self.items[0].x.shape[0] != count:
            return False
        seen = self.known.union(self.served)
        if any(t.id not in seen for t in snapshot.trials):
            return False  # created elsewhere (an ordinary ask, another replica, an attach)
        lag = self.lag(snapshot)
        pending_now = any(t.status == "pending" for t in snapshot.trials)
        return lag <= max_lag and (pending_now or lag == 0)

    def take(self) -> PreparedItem:
        """The next prepared ask (the caller stores it, then calls ``stored``)."""
        return self.items.pop(0)

    def stored(self, trial_ids: list[str]) -> None:
        """The trials created from the item last taken."""
        self.served.extend(trial_ids)
