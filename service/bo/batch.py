"""Several asks served by one computation: each suggested in turn, the earlier ones pending.

When asks on one study arrive while it computes, the service serves them together
(``gmmbo.service.operations``): one snapshot, one model, one pass. Joint qLogNEI over all
their trials would be a single optimisation, but it is the dearer one: at q = 4, n = 40
(K = 3, D = 2, ``gmm-ard``, default effort) it cost 37 s of CPU against 7.9 s for four
single asks with the Kriging believer. So each ask is suggested as if it had been asked on
its own right after the earlier ones: with the same model, their trials pending (the
believer for one trial, qLogNEI for several, as ``suggest`` decides), and the Sobol index
and seed that asks one after the other would have had.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from gmmbo.service.bo.failures import FailureModel
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.suggest import AcquisitionSettings, StudyData, Suggestion, suggest


def suggest_in_turn(
    data: StudyData,
    counts: Sequence[int],
    *,
    model: FittedModel | None = None,
    settings: AcquisitionSettings | None = None,
    failures: FailureModel | None = None,
    others: Sequence[FittedModel] = (),
) -> list[Suggestion]:
    """One suggestion per ask, ``counts[i] x d`` each, in the order of ``counts``.

    Args:
        data: the study as the first ask sees it.
        counts: each ask's number of trials.
        model: a GP fitted on ``data``'s completed trials (needed once any ask is past the
            initial design; ``suggest`` fits one otherwise).
        failures: the failure model of ``data`` (see ``suggest``).
        others: the GPs of the study's other modelled metrics (see ``suggest``).
    """
    out: list[Suggestion] = []
    pending = data.pending_x
    for count in counts:
        step = dataclasses.replace(
            data, pending_x=pending, n_trials=data.n_trials + sum(s.x.shape[0] for s in out)
        )
        suggestion = suggest(
            step, count, model=model, settings=settings, failures=failures, others=others
        )
        out.append(suggestion)
        pending = torch.cat([pending, suggestion.x])
    return out
