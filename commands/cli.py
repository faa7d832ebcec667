"""The ``gmmbo`` command.

Each subcommand lives with the package it drives and is imported only when it runs, so
``gmmbo --help`` works on a bare client install (no torch, no pymunk).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import ClassVar

#: subcommand -> (module with add_arguments(parser) and run(args) -> exit status, summary)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("gmmbo.service.cli", "Run the ask/tell service (HTTP API, one GP per study)."),
    "rollout": ("gmmbo.simulator.cli", "Roll out a GMM policy on the planar arm and print f1, f2."),
    "fit-demos": (
        "gmmbo.simulator.fit_demos",
        "Fit a GMM policy to demonstrated trajectories (EM) and print it as JSON.",
    ),
    "optimize": ("gmmbo.commands.optimize", "Search the arm task for a policy with the service."),
    "demo": ("gmmbo.commands.demo", "A short f2 search on a local service, with pictures."),
    "studies": ("gmmbo.commands.study_commands", "List, show or delete the studies of a service."),
    "keys": ("gmmbo.commands.keys", "Add, list or revoke API keys, on the service's database."),
    "wait": (
        "gmmbo.commands.wait",
        "Wait until a service answers /healthz (after `gmmbo serve &`).",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gmmbo",
        description="Bayesian optimisation of Gaussian-mixture-model robot policies.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run 'gmmbo COMMAND --help' for a command's options and an example.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, summary) in SUBCOMMANDS.items():
        module = _load(module_name)
        cmd = sub.add_parser(
            name,
            help=summary,
            description=getattr(module, "DESCRIPTION", summary),
            epilog=getattr(module, "EPILOG", None),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def _load(module_name: str):  # type: ignore[no-untyped-def]
    try:
        return importlib.import_module(module_name)
    except ImportError as exc:  # an extra is not installed
        return _MissingExtra(module_name, exc)


class _MissingExtra:
    """Stands in for a subcommand whose extra is not installed, and says which one."""

    EXTRAS: ClassVar[dict[str, str]] = {"gmmbo.simulator": "sim", "gmmbo.service": "service"}

    def __init__(self, module_name: str, exc: ImportError) -> None:
        part = ".".join(module_name.split(".")[:2])  # gmmbo.<part>
        self.extra = self.EXTRAS.get(part, "all")
        self.exc = exc
        self.DESCRIPTION = f"(needs: pip install 'gmmbo[{self.extra}]')"

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("args", nargs="*", help=argparse.SUPPRESS)

    def run(self, args: argparse.Namespace) -> int:
        print(f"gmmbo: {missing_extra(self.extra, self.exc)}", file=sys.stderr)
        return 2


def missing_extra(extra: str, exc: ImportError) -> str:
    """The one line that says which extra a command needs, and how to install it."""
    missing = f"no module named {exc.name!r}" if exc.name else str(exc)
    return f"this command needs the '{extra}' extra (pip install 'gmmbo[{extra}]'): {missing}"


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown and not isinstance(getattr(args._run, "__self__", None), _MissingExtra):
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    run: Callable[[argparse.Namespace], int] = args._run
    try:
        return run(args)
    except KeyboardInterrupt:  # Ctrl-C: the command has stopped; a traceback says nothing
        return 130
    except BrokenPipeError:  # `gmmbo studies list --json | head`: the reader has gone
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        return 1


if __name__ == "__main__":
    sys.exit(main())
