"""``gmmbo fit-demos``: fit a GMM policy to demonstrated trajectories and print it as JSON.

Registered by ``commands/cli.py``. numpy is imported with this module (a missing ``sim``
extra is reported as such), scikit-learn when the fit runs, matplotlib only for a picture.
"""

from __future__ import annotations

import argparse
import json
import sys

from gmmbo.simulator.demonstrations import (
    DEFAULT_STARTS,
    InvalidDemonstrationError,
    fit_policy,
    load_demonstrations,
)

DESCRIPTION = """\
Fit a Gaussian mixture policy to demonstrations by EM (scikit-learn's GaussianMixture, k-means
starts, a fixed seed) and print it as JSON {"weights", "means", "covariances"}, components
sorted by time: the policy a study is then built around.

TRAJECTORIES are files of rows (t, x, y, ...), time first: .csv (one demonstration per file;
a header line is skipped), .json (a list of rows, a list of such lists, or
{"demonstrations": [...]}) or .npy (2-D: one demonstration; 3-D: several of equal length)."""

EPILOG = """\
examples:
  gmmbo fit-demos demo_*.csv --components 4 > policy.json
  gmmbo fit-demos demos.npy --components 6 --covariance diagonal --picture demos.png > policy.json

exit status: 0 on success, 2 for unreadable or unusable demonstrations (ragged rows, NaN,
fewer rows than the mixture's parameters, K < 1), with one line on stderr."""

PROG = "gmmbo fit-demos"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``gmmbo fit-demos`` to ``parser``."""
    parser.add_argument("trajectories", nargs="+", metavar="TRAJECTORIES", help="demo files")
    parser.add_argument(
        "-k", "--components", type=int, required=True, metavar="K", help="mixture components"
    )
    parser.add_argument(
        "--covariance",
        choices=("full", "diagonal"),
        default="full",
        help="covariance of each component (default: full)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of EM's starts (default: 0)")
    parser.add_argument(
        "--starts",
        type=int,
        default=DEFAULT_STARTS,
        help=f"EM restarts, the best kept (default: {DEFAULT_STARTS})",
    )
    parser.add_argument(
        "--picture",
        metavar="PNG",
        help="draw the demonstrations, the components and the GMR reference",
    )


def run(args: argparse.Namespace) -> int:
    try:
        demonstrations = load_demonstrations(args.trajectories)
        fitted = fit_policy(
            demonstrations,
            args.components,
            covariance=args.covariance,
            seed=args.seed,
            starts=args.starts,
        )
    except InvalidDemonstrationError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    if args.picture:
        from gmmbo.simulator.picture import draw_demonstrations

        try:
            draw_demonstrations(fitted.demonstrations, fitted.policy, args.picture)
        except OSError as exc:
            print(f"{PROG}: cannot write {args.picture}: {exc.strerror or exc}", file=sys.stderr)
            return 2
    json.dump(fitted.policy.model_dump(mode="json"), sys.stdout)
    sys.stdout.write("\n")
    n_rows = sum(d.shape[0] for d in fitted.demonstrations)
    print(
        f"{PROG}: {args.components} components fitted to {len(fitted.demonstrations)} "
        f"demonstrations ({n_rows} rows, {fitted.n_parameters} parameters); "
        f"mean log density {fitted.log_likelihood:.3f} per row",
        file=sys.stderr,
    )
    return 0
