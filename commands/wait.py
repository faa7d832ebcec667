"""``gmmbo wait``: block until a gmmbo service answers ``/healthz``.

``gmmbo serve`` takes seconds to start (it imports torch); a script that starts it in the
background runs ``gmmbo wait`` before its first request. Needs httpx only.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time

import httpx

from gmmbo.client._base import DEFAULT_URL, URL_VARIABLE

DESCRIPTION = """\
Wait until the gmmbo service at --url (default: $GMMBO_URL, else http://127.0.0.1:8000)
answers GET /healthz with 200, then print that it is ready. Exits 1 after --timeout
seconds, or at once when the process --pid (the service started in the background) has
exited: its log then says why it did not start."""

EPILOG = """\
examples:
  gmmbo serve > serve.log 2>&1 &
  gmmbo wait --pid $!                   # until http://127.0.0.1:8000/healthz answers
  gmmbo wait --url http://127.0.0.1:9000 --timeout 120"""

#: Seconds between two polls, and the longest one poll may take.
POLL_SECONDS = 0.2
REQUEST_TIMEOUT_SECONDS = 2.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``gmmbo wait`` to ``parser``."""
    parser.add_argument(
        "--url",
        default=None,
        help=f"the service (default: ${URL_VARIABLE}, else {DEFAULT_URL})",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        metavar="SECONDS",
        help="give up after this long (default 60)",
    )
    parser.add_argument(
        "--pid",
        type=int,
        default=None,
        help="the service's process (e.g. $! after `gmmbo serve &`): stop waiting if it exits",
    )


def _alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (a zombie, exited but not reaped, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    with contextlib.suppress(OSError), open(f"/proc/{pid}/stat", encoding="ascii") as stat:
        return stat.read().rsplit(")", 1)[-1].split()[0] != "Z"
    return True


def wait_until_ready(url: str, timeout: float, pid: int | None = None) -> str | None:
    """Poll ``url``/healthz until it answers 200; ``None`` then, else why it gave up."""
    deadline = time.monotonic() + timeout
    last = "no answer"
    with httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_SECONDS) as http:
        while True:
            try:
                response = http.get("/healthz")
            except httpx.TransportError as exc:
                last = f"{type(exc).__name__}: {exc}"
            else:
                if response.status_code == 200:
                    return None
                last = f"status {response.status_code}"
            if pid is not None and not _alive(pid):
                return f"process {pid} exited before {url} answered (its log says why)"
            if time.monotonic() >= deadline:
                return f"{url}/healthz did not answer 200 within {timeout:g} s (last: {last})"
            time.sleep(POLL_SECONDS)


def run(args: argparse.Namespace) -> int:
    """Run ``gmmbo wait``; returns the exit status."""
    url = (args.url or os.environ.get(URL_VARIABLE) or DEFAULT_URL).rstrip("/")
    if not url.startswith(("http://", "https://")):
        print(f"gmmbo wait: --url: expected http(s)://host[:port], got {url!r}", file=sys.stderr)
        return 2
    problem = wait_until_ready(url, args.timeout, args.pid)
    if problem is not None:
        print(f"gmmbo wait: {problem}", file=sys.stderr)
        return 1
    print(f"gmmbo service at {url} is ready")
    return 0
