"""What every benchmark records about the machine and the code it ran on.

:func:`describe` is the ``"machine"`` entry of a benchmark's JSON: the same first keys for
all of them (``cpu_model``, ``cores``, ``load_average_at_start``, ``platform``, ``python``),
then what that benchmark adds (library versions, torch threads, the git revision, ...).
"""

from __future__ import annotations

import contextlib
import functools
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

__all__ = [
    "cpu_model",
    "describe",
    "git_revision",
    "last_change",
    "load_average",
    "usable_cores",
]

ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as info:
        for line in info:
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (empty where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover - not on Linux
        return []


def _git(*args: str, root: Path = ROOT) -> str | None:
    """``git ARGS``'s output in the repository at ``root``, ``None`` if it fails or says
    nothing (no git, not a repository, an unknown revision)."""
    try:
        result = subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return (result.stdout.strip() or None) if result.returncode == 0 else None


def git_revision() -> str | None:
    """``git describe --always --dirty`` of the checkout, or ``None`` outside one."""
    return _git("describe", "--always", "--dirty")


@functools.cache
def last_change(revision: str, paths: tuple[str, ...], root: Path = ROOT) -> str | None:
    """The last commit at or before ``revision`` that changed any of ``paths`` (its full
    hash) in the repository at ``root``, or ``None`` if that is unknown: no git, an unknown
    revision, or a dirty tree (``git describe --dirty``'s ``-dirty``), whose code no commit
    holds."""
    if not revision or revision.endswith("-dirty"):
        return None
    return _git("rev-list", "-1", revision, "--", *paths, root=root)


def usable_cores() -> int | None:
    """The cores this process may run on (its affinity), ``None`` where the OS does not say."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return None  # pragma: no cover - not on Linux


def describe(**extra: Any) -> dict[str, Any]:
    """The machine, as every benchmark records it (call it when the run starts: it reads the
    load average), followed by ``extra``."""
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "load_average_at_start": load_average(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        **extra,
    }
