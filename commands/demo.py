"""``gmmbo demo``: a short f2 search on a local service, and where its pictures are.

What ``make demo`` runs. It is ``gmmbo optimize --task f2`` with a small budget, the
``auto`` kernel (the default) and a fixed seed (see ``commands/optimize.py``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gmmbo.commands.optimize import SearchOptions, add_search_arguments, run_search

DEFAULT_BUDGET = 30
DEFAULT_OUT = Path("gmmbo-demo")

DESCRIPTION = """\
A short demonstration: start a local gmmbo service (on a temporary SQLite database), search
the simulator's default task for the GMM policy whose final hand position is closest to the
target (f2 = ||x_T - x_hat||, minimised) in 30 rollouts with the default (auto) kernel, then
print where the pictures are: the best cost so far, the best policy's rollout, and which
mixture component the GP, fitted to all 30 trials at the end, finds f2 to depend on.

Measured with seeds 0, 1 and 2 (docs/client.md): auto chose the trajectory kernel each
time; the relevance named component 4, the last one, whose box holds the target (0.99 or
more), and the best f2 was 0.69, 1.7 and 2.4 mm. Which kernel auto picks depends on the seed
and the budget. Takes one to a few minutes.

With --objectives f1:max,f2:min it searches for the front of both costs and draws it
(pareto_front.png); --constraint 'f1>=0.02' keeps to policies away from singular poses.

It is `gmmbo optimize --task f2` with fewer choices; see `gmmbo optimize --help`."""

EPILOG = """\
examples:
  gmmbo demo                       # writes ./gmmbo-demo/; open the printed URL to watch
  gmmbo demo --server http://127.0.0.1:8000   # on a running `gmmbo serve`, kept afterwards
  gmmbo demo --out /tmp/demo --budget 50 --seed 1
  gmmbo demo --objectives f1:max,f2:min   # both costs: draws the Pareto front"""

PROG = "gmmbo demo"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``gmmbo demo`` to ``parser``."""
    add_search_arguments(parser, budget=DEFAULT_BUDGET, out=DEFAULT_OUT)


def run(args: argparse.Namespace) -> int:
    """Run ``gmmbo demo``; returns the exit status."""
    options = SearchOptions(
        task="f2",
        budget=args.budget,
        workers=args.workers,
        kernel="auto",
        seed=args.seed,
        server=args.server,
        out=args.out,
        objectives=args.objectives,
        constraints=tuple(args.constraints),
    )
    status, outcome = run_search(options, PROG)
    if outcome is not None:
        print("pictures:")
        for path in outcome.written:
            if path.suffix == ".png":
                print(f"  {path}")
    return status
