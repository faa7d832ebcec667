"""``gmmbo rollout``: roll a GMM policy out on a task and print f1, f2 (and its metrics) as JSON.

Without ``--task`` the default task, exactly as before; ``--task NAME`` selects a task of
:mod:`gmmbo.simulator.suite` (``--list-tasks`` lists them).

Registered by ``commands/cli.py``. numpy and pymunk are imported with this module (so a
missing ``sim`` extra is reported as such); matplotlib only when a picture is asked for.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gmmbo.simulator.demonstrator import simulate_demonstrations
from gmmbo.simulator.errors import (
    InvalidConfigError,
    InvalidPolicyError,
    RolloutAbortedError,
    SimulatorError,
)
from gmmbo.simulator.policy import parse_policy
from gmmbo.simulator.suite import FAILING_TASKS, SUITE, SuiteTask, suite_task
from gmmbo.simulator.task import ReachingTask, default_task

DESCRIPTION = """\
Roll a GMM policy out on the default task (a planar two-link arm in pymunk, Fig. 3 of the
paper) and print a JSON object with f1 = min_t det(J^T J) (larger: farther from singular),
f2 = ||x_T - x_hat|| (smaller: closer to the target) and diagnostics (tracking error,
torque saturation, ...).

POLICY is a JSON file {"weights": [K], "means": [K][3], "covariances": [K][3][3]} over
(t, x, y) with t in seconds (the horizon is 2 s) and x, y in metres (--joint-space: over
(t, q1, q2) in radians), or an object with such a "policy" field (e.g. a trial); "-" reads
stdin.

--task NAME rolls out on a task of the suite instead (T0-f1, T0-f2, T1, ..., T5, and F1
whose rollouts can fail; see --list-tasks) and adds "task", "metric", "goal" and "metrics"
(every metric of the task's evaluation, with --seed as the evaluation seed, default 0) to
the JSON, and the task's metric itself (e.g. "cost") if it is not f1 or f2. A rollout that
the task aborts (F1: the elbow's joint limit) adds "failed": true and "failure" (why)
instead of "metrics", and exits 1: a failed trial."""

EPILOG = """\
examples:
  gmmbo rollout --policy-space > space.json       # the space a study is created with
  gmmbo rollout --example --seed 1 > policy.json  # a random policy of that space
  gmmbo rollout policy.json                       # deterministic rollout: f1, f2, ...
  gmmbo rollout policy.json --stochastic --seed 7 --picture rollout.png --gif rollout.gif
  gmmbo rollout --demonstrations 8 > demos.json   # demonstrations for gmmbo fit-demos
  gmmbo rollout --list-tasks                      # the task suite
  gmmbo rollout --task T1 --policy-space > t1.json
  gmmbo rollout --task T1 policy.json             # ... plus "metrics": {"cost": ...}

exit status: 0 on success, 2 for an unreadable or invalid policy or an unknown task (one
line on stderr), 1 if the simulation failed or the task aborted the rollout."""

PROG = "gmmbo rollout"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``gmmbo rollout`` to ``parser``."""
    parser.add_argument("policy", nargs="?", metavar="POLICY", help="policy JSON file, or -")
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the stochastic rollout (and of the gray rollouts and --example); "
        "default: fresh for rollouts, 0 for --example",
    )
    parser.add_argument(
        "--stochastic",
        action="store_true",
        help="sample around the conditional mean with temporally correlated noise",
    )
    parser.add_argument("--picture", metavar="PATH", help="write a PNG of the rollout")
    parser.add_argument("--gif", metavar="PATH", help="write a GIF animation of the rollout")
    parser.add_argument(
        "--samples",
        type=int,
        default=8,
        metavar="N",
        help="stochastic rollouts drawn in gray on the picture (default 8)",
    )
    parser.add_argument(
        "--trajectory",
        action="store_true",
        help="include the recorded arrays (t, q, qd, hand, references, torques) in the JSON",
    )
    parser.add_argument(
        "--example",
        action="store_true",
        help="print a random policy of the default task's space (drawn with --seed) and exit",
    )
    parser.add_argument(
        "--policy-space",
        action="store_true",
        help="print the default task's policy space (a SpaceSpec) and exit",
    )
    parser.add_argument(
        "--demonstrations",
        type=int,
        metavar="N",
        help="print N simulated demonstrations of the default reach as JSON "
        '{"demonstrations": [[[t, x, y], ...], ...]} (seeded by --seed) and exit',
    )
    parser.add_argument(
        "--task",
        metavar="NAME",
        default=None,
        help="a task of the suite (see --list-tasks); default: the default task, as T0-f2",
    )
    parser.add_argument("--list-tasks", action="store_true", help="list the suite's tasks and exit")
    parser.add_argument(
        "--joint-space",
        action="store_true",
        help="policies are GMMs over (t, q1, q2) (joint angles, radians) instead of (t, x, y); "
        "also for --example and --policy-space",
    )


class _UsageError(Exception):
    """A bad input: reported in one line, exit status 2."""


def _read_policy(source: str) -> dict[str, Any]:
    name = "stdin" if source == "-" else source
    try:
        text = sys.stdin.read() if source == "-" else Path(source).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise _UsageError(f"cannot read {name}: {reason}") from None
    try:
        body = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _UsageError(f"{name} is not valid JSON: {exc}") from None
    if isinstance(body, dict) and set(body) != {"weights", "means", "covariances"}:
        inner = body.get("policy")
        if isinstance(inner, dict):
            body = inner
    if not isinstance(body, dict):
        raise _UsageError(f"invalid policy in {name}: expected a JSON object")
    return body


def _check_output(path: str | None, option: str) -> None:
    if path is not None and not Path(path).resolve().parent.is_dir():
        raise _UsageError(f"{option}: the directory of {path} does not exist")


def _print_json(body: object) -> None:
    try:
        print(json.dumps(body, indent=2, allow_nan=False), flush=True)
    except BrokenPipeError:  # e.g. piped into `head`: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _list_tasks() -> int:
    for name in SUITE + FAILING_TASKS:
        task = suite_task(name)
        _print_line(
            f"{name:6} {task.goal:8} {task.metric:4} K={task.n_components:<2} "
            f"{task.space().covariance:8} {task.space().weights:7} {task.description}"
        )
    return 0


def _print_line(text: str) -> None:
    try:
        print(text, flush=True)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _run(args: argparse.Namespace, task: ReachingTask, suite: SuiteTask | None) -> int:
    if args.policy_space:
        _print_json(task.space().model_dump(mode="json"))
        return 0
    if args.demonstrations is not None:
        if args.joint_space or suite is not None:
            raise _UsageError("--demonstrations: only for the default task in task space")
        if args.demonstrations < 1:
            raise _UsageError("--demonstrations must be at least 1")
        demos = simulate_demonstrations(
            task.config.rollout, args.demonstrations, seed=0 if args.seed is None else args.seed
        )
        _print_json({"demonstrations": [np.round(d, 6).tolist() for d in demos]})
        return 0
    if args.example:
        rng = np.random.default_rng(0 if args.seed is None else args.seed)
        _print_json(task.sample_policy(rng).model_dump(mode="json"))
        return 0
    if args.policy is None:
        raise _UsageError("a POLICY file is needed (or --example / --policy-space)")
    if args.samples < 0:
        raise _UsageError("--samples must be non-negative")
    _check_output(args.picture, "--picture")
    _check_output(args.gif, "--gif")
    source = "stdin" if args.policy == "-" else args.policy
    try:
        policy = parse_policy(_read_policy(args.policy))
        result = task.rollout(policy, seed=args.seed, stochastic=args.stochastic)
    except InvalidPolicyError as exc:
        raise _UsageError(f"invalid policy in {source}: {exc}") from None
    if args.picture or args.gif:
        from gmmbo.simulator.picture import animate_rollout, draw_rollout

        config = task.config.rollout
        if args.picture:
            base = 0 if result.seed is None else result.seed
            others = [
                task.rollout(policy, seed=base + 1 + i, stochastic=True)
                for i in range(args.samples)
            ]
            if suite is None:
                draw_rollout(
                    result, policy, config, args.picture, others=others, space=task.space()
                )
            else:
                from gmmbo.simulator.suite import draw_task

                draw_task(suite, result, policy, args.picture, others=others)
        if args.gif:
            animate_rollout(result, policy, config, args.gif, space=task.space())
    body = result.to_json_dict(arrays=args.trajectory)
    body["policy_space"] = task.policy_space
    if suite is not None:
        body.update(task=suite.name, metric=suite.metric, goal=suite.goal)
        try:
            metrics = suite.evaluate(policy, seed=0 if args.seed is None else args.seed)
        except RolloutAbortedError as exc:
            # A failed trial, not a broken command: say so on stdout too, for a script
            # that tells the service `failed` (the exit status is 1, as for a diverged one).
            body.update(failed=True, failure=str(exc))
            _print_json(body)
            print(f"{PROG}: rollout failed: {exc}", file=sys.stderr)
            return 1
        body.update(metrics=metrics)
        body.setdefault(suite.metric, metrics[suite.metric])
    _print_json(body)
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``gmmbo rollout``; returns the exit status."""
    try:
        if args.list_tasks:
            return _list_tasks()
        suite: SuiteTask | None = None
        if args.task is None:
            task = default_task()
        else:
            try:
                suite = suite_task(args.task)
            except InvalidConfigError as exc:
                raise _UsageError(f"--task: {exc}") from None
            if args.joint_space:
                raise _UsageError("--joint-space is for the default task only, not with --task")
            task = suite.reaching_task
        if args.joint_space:
            rollout = dataclasses.replace(task.config.rollout, policy_space="joint")
            task = ReachingTask(dataclasses.replace(task.config, rollout=rollout))
        return _run(args, task, suite)
    except _UsageError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except SimulatorError as exc:
        print(f"{PROG}: simulation failed: {exc}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m gmmbo.simulator.cli``), same as ``gmmbo rollout``."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
