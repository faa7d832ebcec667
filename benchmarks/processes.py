"""A process tree's CPU time, read from ``/proc``: how benchmarks tell a server is idle.

A ``gmmbo serve`` refits its GP after each tell, in a spawned worker process; a benchmark that
wants every ask to see an up-to-date model (a robot whose rollout takes longer than a refit)
waits until the CPU time of the server and its descendants stops growing.
"""

from __future__ import annotations

import contextlib
import os
import time

#: The tree counts as idle when its CPU time grows by less than this over one window.
IDLE_CPU_SECONDS = 0.02
IDLE_WINDOW_SECONDS = 0.25
IDLE_TIMEOUT_SECONDS = 300.0


def proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/PID/stat`` after the command name (state is field 0)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as stat:
            return stat.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def descendants(pid: int) -> list[int]:
    """Pids of the living descendants of ``pid`` (Linux; empty elsewhere)."""
    children: dict[int, list[int]] = {}
    with contextlib.suppress(OSError):
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            fields = proc_stat(int(entry))
            if fields is not None:
                children.setdefault(int(fields[1]), []).append(int(entry))
    found: list[int] = []
    stack = list(children.get(pid, []))
    while stack:
        child = stack.pop()
        found.append(child)
        stack.extend(children.get(child, []))
    return found


def tree_cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of ``pid`` and its descendants (all their threads), ``None`` if
    ``pid`` is gone. Includes the children that ended, so that the figure never goes back."""
    total = 0.0
    for member in [pid, *descendants(pid)]:
        fields = proc_stat(member)
        if fields is None:
            if member == pid:
                return None
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime
        if member == pid:
            total += int(fields[13]) + int(fields[14])  # cutime, cstime: reaped children
    return total / os.sysconf("SC_CLK_TCK")


def wait_idle(pid: int) -> float:
    """Wait until the CPU time of ``pid``'s tree stops growing; the seconds waited.

    Without /proc it sleeps for two seconds instead.
    """
    start = time.perf_counter()
    last = tree_cpu_seconds(pid)
    if last is None:  # pragma: no cover - not on Linux
        time.sleep(2.0)
        return time.perf_counter() - start
    while time.perf_counter() - start < IDLE_TIMEOUT_SECONDS:
        time.sleep(IDLE_WINDOW_SECONDS)
        now = tree_cpu_seconds(pid)
        if now is None or now - last < IDLE_CPU_SECONDS:
            break
        last = now
    return time.perf_counter() - start
