"""An ask's phases: its wait behind other computations and its share of its own."""

from __future__ import annotations

import math

from gmmbo.service.ask_phases import ASK_PHASES, AskComputation


def computation() -> AskComputation:
    """Started at 10: model 10-14, suggest 14-15, insert 15-15.5."""
    done = AskComputation("s", started=10.0)
    done.intervals += [("model", 10.0, 14.0), ("suggest", 14.0, 15.0), ("insert", 15.0, 15.5)]
    return done


def test_an_ask_that_waited_for_an_earlier_computation_counts_that_as_queue() -> None:
    phases = computation().breakdown(arrived=7.0, answered=15.5)

    assert phases["queue"] == 3.0
    assert (phases["model"], phases["suggest"], phases["insert"]) == (4.0, 1.0, 0.5)
    assert phases["other"] == 0.0
    assert set(phases) == set(ASK_PHASES)


def test_an_ask_that_arrived_during_the_model_phase_counts_only_its_part() -> None:
    phases = computation().breakdown(arrived=12.5, answered=15.6)

    assert phases["queue"] == 0.0
    assert phases["model"] == 1.5
    assert math.isclose(phases["other"], 0.1)
    assert math.isclose(sum(phases.values()), 15.6 - 12.5)


def test_the_computation_sums_its_phases_over_attempts() -> None:
    done = computation()
    done.intervals.append(("model", 16.0, 16.25))

    assert done.seconds() == {"model": 4.25, "suggest": 1.0, "insert": 0.5}
