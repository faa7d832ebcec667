"""``gmmbo studies list | show NAME | model NAME | delete NAME``: the studies of a running
service.

A study is named by its name or its id wherever one is expected (``Study.load``'s rule: the
study called NAME, else the study whose id is NAME). Needs the client only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

from gmmbo.client._base import API_KEY_VARIABLE, DEFAULT_URL, URL_VARIABLE
from gmmbo.client.exceptions import AmbiguousStudyNameError, GmmboClientError
from gmmbo.client.schema import ModelSummary, StudyPublic, TrialPublic
from gmmbo.client.study import Study, find_study
from gmmbo.client.sync import Client

DESCRIPTION = f"""\
List, show, read the model of and delete the studies of a running gmmbo service (--url,
default: ${URL_VARIABLE}, else {DEFAULT_URL}; the API key from ${API_KEY_VARIABLE}). NAME is a
study's name or its id; a name that several studies share is refused with their ids
(`delete --all` takes them all).
--json prints JSON instead of text, for scripts."""

EPILOG = """\
examples:
  gmmbo studies list
  gmmbo studies show reach-f2
  gmmbo studies show reach-f2 --json | jq .best_trial.values
  gmmbo studies model reach-f2
  gmmbo studies model reach-two-costs --metric f1
  gmmbo studies delete 912530387ed64fbd8f37995c8623b227
  gmmbo studies delete reach-x --all

exit status: 0, 1 if the service refused or could not be reached (or no study has that
name), 2 for bad usage."""

PROG = "gmmbo studies"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the subcommands of ``gmmbo studies`` to ``parser``."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--url", default=None, help=f"the service (default: ${URL_VARIABLE}, else {DEFAULT_URL})"
    )
    common.add_argument("--json", action="store_true", help="print JSON")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    actions.add_parser(
        "list", parents=[common], help="every study you can see, oldest first"
    ).set_defaults(_action=_list)
    show = actions.add_parser(
        "show", parents=[common], help="one study: space, objective, trials, best trial"
    )
    show.add_argument("name", metavar="NAME", help="the study's name or id")
    show.set_defaults(_action=_show)
    model = actions.add_parser(
        "model",
        parents=[common],
        help="the fitted GP: which mixture component the objective depends on",
    )
    model.add_argument("name", metavar="NAME", help="the study's name or id")
    model.add_argument(
        "--metric",
        default=None,
        help="another modelled metric's GP (a second objective, a constrained metric)",
    )
    model.set_defaults(_action=_model)
    delete = actions.add_parser(
        "delete", parents=[common], help="delete a study and all its trials"
    )
    delete.add_argument("name", metavar="NAME", help="the study's name or id")
    delete.add_argument(
        "--all", action="store_true", help="delete every study of that name, if there are several"
    )
    delete.set_defaults(_action=_delete)


def run(args: argparse.Namespace) -> int:
    """Run ``gmmbo studies ACTION``; returns the exit status."""
    url = args.url or os.environ.get(URL_VARIABLE) or DEFAULT_URL
    action: Callable[[Client, argparse.Namespace], None] = args._action
    try:
        with Client(url) as client:
            action(client, args)
    except ValueError as exc:  # a malformed --url
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except (GmmboClientError, AmbiguousStudyNameError) as exc:
        print(f"{PROG} {args.action}: {exc}", file=sys.stderr)
        return 1
    return 0


# ---------------------------------------------------------------------------- the actions


def _list(client: Client, args: argparse.Namespace) -> None:
    studies = client.list_studies()
    if args.json:
        _print_json([study.model_dump(mode="json") for study in studies])
        return
    if not studies:
        print(f"no studies at {client.base_url}")
        return
    rows = [("ID", "NAME", "OBJECTIVE", "KERNEL", "TRIALS", "CREATED (UTC)")]
    rows += [
        (
            s.id,
            s.name,
            f"{s.objective.metric} ({s.objective.goal})",
            s.kernel,
            f"{s.n_completed}/{s.n_trials}",
            f"{s.created_at:%Y-%m-%d %H:%M:%S}",
        )
        for s in studies
    ]
    _print_table(rows)


def _show(client: Client, args: argparse.Namespace) -> None:
    study = Study.load(client, args.name)
    trials = study.trials()
    best = study.best()
    front = study.pareto_front() if study.multi_objective else []
    if args.json:
        _print_json(
            {
                "study": study.info.model_dump(mode="json"),
                "best_trial": None if best is None else best.model_dump(mode="json"),
                "pareto_front": [t.model_dump(mode="json") for t in front],
            }
        )
        return
    for line in describe(study.info, trials, best, front):
        print(line)


def _model(client: Client, args: argparse.Namespace) -> None:
    study = Study.load(client, args.name)
    summary = study.model(args.metric)
    if args.json:
        _print_json(summary.model_dump(mode="json"))
        return
    for line in describe_model(study.info, summary):
        print(line)


def _delete(client: Client, args: argparse.Namespace) -> None:
    try:
        doomed = [find_study(client, args.name)]
    except AmbiguousStudyNameError as exc:
        if not args.all:
            raise
        doomed = exc.studies
    for study in doomed:
        client.delete_study(study.id)
    if args.json:
        _print_json({"deleted": [{"id": s.id, "name": s.name} for s in doomed]})
        return
    for study in doomed:
        print(f"deleted study {study.id} ({study.name}, {study.n_trials} trials)")


# ---------------------------------------------------------------------------- the output


def describe(
    study: StudyPublic,
    trials: Sequence[TrialPublic],
    best: TrialPublic | None,
    front: Sequence[TrialPublic] = (),
) -> list[str]:
    """The lines ``gmmbo studies show`` prints."""
    space = study.space
    counts = Counter(trial.status for trial in trials)
    metric = study.objective.metric
    lines = [
        f"{study.name}  {study.id}",
        f"  created    {study.created_at:%Y-%m-%d %H:%M:%S} UTC",
        "  objective  " + ", ".join(f"{o.goal} {o.metric}" for o in study.objectives),
        *(f"  subject to {c.metric} {c.op} {c.bound:g}" for c in study.constraints),
        f"  kernel     {study.kernel}",
        f"  space      K = {space.n_components} components in D = {space.n_dims} dimensions, "
        f"{space.covariance} covariances, {space.weights} weights",
        f"  design     {study.n_initial} trials "
        + ("(the space's centre, then Sobol points)" if study.start_at_centre else "(Sobol)")
        + ", seed "
        + (str(study.seed) if study.seed is not None else "from the id"),
        f"  trials     {len(trials)}: {counts['completed']} completed, "
        f"{counts['pending']} pending, {counts['failed']} failed",
    ]
    if len(study.objectives) > 1:
        names = [o.metric for o in study.objectives]
        lines.append(f"  front      {len(front)} trials (non-dominated, feasible)")
        for trial in front:
            got = trial.values or {}
            shown = ", ".join(f"{m} = {got[m]:.4g}" for m in names)
            lines.append(f"             trial {trial.number}: {shown}")
    elif best is not None and best.values is not None:
        others = ", ".join(f"{k} = {v:.4g}" for k, v in best.values.items() if k != metric)
        lines.append(
            f"  best       trial {best.number}: {metric} = {best.values[metric]:.4g}"
            + (f" ({others})" if others else "")
        )
    else:
        lines.append("  best       none yet")
    return lines


#: Characters of the longest relevance bar.
BAR_WIDTH = 40


def describe_model(study: StudyPublic, summary: ModelSummary) -> list[str]:
    """The lines ``gmmbo studies model`` prints: the kernel, each component's relevance as
    a bar, the hyperparameters."""
    kernel = summary.kernel + (" (chosen by auto)" if summary.requested_kernel == "auto" else "")
    lines = [
        f"{study.name}  {study.id}",
        f"  GP of      {summary.metric or study.objective.metric}",
        f"  kernel     {kernel}, {summary.n_observations} observations",
        "  relevance  (share of the posterior mean's variance owed to each component)",
    ]
    for k, share in enumerate(summary.component_relevance):
        bar = "#" * round(BAR_WIDTH * share)
        lines.append(f"    component {k + 1:<3} {100 * share:5.1f} %  {bar}")
    if summary.component_lengthscales is not None:
        shown = ", ".join(f"{value:.3g}" for value in summary.component_lengthscales)
        lines.append(f"  component lengthscales  {shown}")
    lines.append(f"  outputscale {summary.outputscale:.3g}, noise {summary.noise:.3g}")
    for candidate in summary.candidates:
        score = candidate.loo_log_density
        lines.append(
            f"  candidate  {candidate.kernel:<12} LOO log density "
            + ("-" if score is None else f"{score:.3f}")
            + (" (in use)" if candidate.kernel == summary.kernel else "")
        )
    if summary.failures is not None:
        lines.append(
            f"  failures   {summary.failures.n_failures} failed, "
            f"{summary.failures.n_successes} completed: asks weigh the probability of success"
        )
    return lines


def _print_table(rows: Sequence[Sequence[str]]) -> None:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print(
            "  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip()
        )


def _print_json(value: Any) -> None:
    json.dump(value, sys.stdout, indent=2)
    sys.stdout.write("\n")
