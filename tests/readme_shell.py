"""Run the README's shell walk-through as written, and compare what it prints with the
README.

The walk-through is every ```` ```console ```` block after a ``<!-- readme-test: NAME
(shell) -->`` marker, in order. In a block, ``$ `` starts a command; the lines after it
belong to the command until bash can parse it (a quote, a brace or a ``do`` left open, a
trailing backslash), and the lines after that, up to the next ``$ ``, are what it printed.
A ``...`` line stands for one or more lines left out.

The commands run in one bash process, in a fresh directory (where ``.venv`` links to the
virtualenv running the tests, so ``source .venv/bin/activate`` works as in a clone), with
the README's port 8000 replaced by a free one and ``gmmbo wait`` given a longer
``--timeout`` than its default (``WAIT_TIMEOUT_SECONDS``). What each command printed must match the
README line by line, up to what changes from run to run: ids, times and numbers; JSON
lines must have the same keys and value types, and the same strings except for ids, times
and the name of the kernel ``auto`` chose.

``python -m tests.readme_shell [--write]`` runs it and prints each command's output; with
``--write`` it puts that output into README.md, keeping the ``...`` lines where they are
(the way the README's transcripts are regenerated from one real run).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args

from gmmbo.client.schema import FittedKernelName

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
README_PORT = "8000"
#: ``gmmbo wait``'s default of 60 s is for a person at a terminal; on a loaded test machine
#: ``gmmbo serve`` can take longer than that to import torch and start answering.
WAIT_TIMEOUT_SECONDS = 300
MARKER = re.compile(
    r"<!-- readme-test: (?P<name>[\w-]+) \(shell\) -->\s*```console\n(.*?)```", re.S
)
ELLIPSIS = "..."
_BEGIN, _END = "@@readme-begin", "@@readme-end"
_KERNELS = frozenset(get_args(FittedKernelName))


@dataclass
class Command:
    """One ``$`` command of the README and the output the README shows for it."""

    text: str
    shown: list[str]
    #: Where its output lines sit in README.md (0-based line numbers), for ``--write``.
    shown_at: list[int] = field(default_factory=list)


def _complete(command: str) -> bool:
    """Whether bash can parse ``command`` as it is (nothing left open)."""
    if command.endswith("\\"):
        return False
    check = subprocess.run(
        ["bash", "-n", "-c", command], capture_output=True, text=True, timeout=30
    )
    return not re.search(r"unexpected (end of file|EOF)", check.stderr)


def commands(name: str = "walkthrough", text: str | None = None) -> list[Command]:
    """The commands of the walk-through ``name``, with their README outputs."""
    text = README.read_text() if text is None else text
    found: list[Command] = []
    for block in MARKER.finditer(text):
        if block["name"] != name:
            continue
        first_line = text.count("\n", 0, block.start(2))
        lines = block[2].splitlines()
        i = 0
        while i < len(lines):
            if not lines[i].startswith("$ "):
                raise ValueError(f"README line {first_line + i + 1}: output before a command")
            command = lines[i][2:]
            i += 1
            while not _complete(command) and i < len(lines):
                command += "\n" + lines[i]
                i += 1
            current = Command(command, [])
            while i < len(lines) and not lines[i].startswith("$ "):
                current.shown.append(lines[i])
                current.shown_at.append(first_line + i)
                i += 1
            found.append(current)
    return found


@dataclass
class Run:
    """What the commands printed, by command, and how each ended."""

    outputs: list[list[str]]
    statuses: list[int]
    stderr: str
    directory: Path


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def _as_run(text: str, port: str) -> str:
    """A README command as the walk-through runs it: on ``port``, ``gmmbo wait`` patient."""
    text = text.replace(README_PORT, port)
    if text.startswith("gmmbo wait") and "--timeout" not in text:
        text = text.replace("gmmbo wait", f"gmmbo wait --timeout {WAIT_TIMEOUT_SECONDS}", 1)
    return text


def run(
    found: list[Command],
    directory: Path,
    *,
    timeout: float = 900.0,
    settings: dict[str, str] | None = None,
) -> Run:
    """Run ``found`` in one bash in ``directory``; the service it starts is stopped after.

    The bash gets none of the caller's ``GMMBO_*`` variables, only ``settings``'."""
    port = str(free_port())
    (directory / ".venv").symlink_to(Path(sys.prefix), target_is_directory=True)
    script = ["cd " + _quote(str(directory))]
    for index, command in enumerate(found):
        script.append(f"printf '\\n{_BEGIN} {index}\\n'")
        script.append(_as_run(command.text, port))
        script.append(f"printf '\\n{_END} {index} %s\\n' \"$?\"")
    # Whatever the walk-through left running (it stops its service itself) ends here.
    script.append("kill $(jobs -p) 2>/dev/null; wait")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("GMMBO_", "VIRTUAL_ENV"))}
    env |= settings or {}
    # Its own process group: if the run is cut short (its timeout, pytest's), the service it
    # started in the background goes down with the bash rather than outliving the test.
    process = subprocess.Popen(
        ["bash", "--noprofile", "--norc", "-c", "\n".join(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        stdout, stderr = process.communicate(timeout=timeout)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    outputs: list[list[str]] = [[] for _ in found]
    statuses = [-1] * len(found)
    current: int | None = None
    for line in stdout.splitlines():
        if line.startswith(_BEGIN):
            current = int(line.split()[1])
        elif line.startswith(_END):
            _, ended, status = line.split()
            statuses[int(ended)] = int(status)
            current = None
        elif current is not None:
            outputs[current].append(line)
    for output in outputs:  # the marker's own leading newline
        while output and not output[-1].strip():
            output.pop()
    return Run(outputs, statuses, stderr, directory)


def _quote(text: str) -> str:
    return "'" + text.replace("'", "'\\''") + "'"


# ------------------------------------------------------------------------------ matching

_ID = re.compile(r"\b[0-9a-f]{32}\b")
_TIME = re.compile(r"\d{4}-\d\d-\d\d[T ]\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)?")
_NUMBER = re.compile(r"-?\d+(\.\d+)?([eE][+-]?\d+)?")


def normalised(text: str) -> str:
    """``text`` with what changes between runs (ids, times, numbers, kernel choices and
    spacing) replaced by placeholders."""
    text = _TIME.sub("<time>", text)
    text = _ID.sub("<id>", text)
    text = _NUMBER.sub("<n>", text)
    text = re.sub(r"\b(" + "|".join(sorted(_KERNELS, key=len, reverse=True)) + r")\b", "<k>", text)
    return " ".join(text.split())


def shape(value: Any) -> Any:
    """A JSON value's shape: keys, types, lengths, and strings as ``normalised``."""
    if isinstance(value, dict):
        return {key: shape(item) for key, item in value.items()}
    if isinstance(value, list):
        return [shape(item) for item in value]
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, int | float):
        return "<number>"
    return normalised(str(value))


def same_line(shown: str, printed: str) -> bool:
    """Whether the README's line ``shown`` stands for the line ``printed``."""
    try:
        return shape(json.loads(shown)) == shape(json.loads(printed))
    except ValueError:
        return normalised(shown) == normalised(printed)


def match(shown: list[str], printed: list[str]) -> list[int] | None:
    """For each README line that is not ``...``, the index of the printed line it stands
    for, or ``None`` if the output does not fit. Lines without ``...`` between them match
    consecutive lines; each ``...`` stands for one or more printed lines."""
    segments: list[list[str]] = [[]]
    for line in shown:
        if line.strip() == ELLIPSIS:
            segments.append([])
        else:
            segments[-1].append(line)

    def fits(segment: list[str], at: int) -> bool:
        return at + len(segment) <= len(printed) and all(
            same_line(line, printed[at + j]) for j, line in enumerate(segment)
        )

    def place(k: int, earliest: int) -> list[int] | None:
        segment = segments[k]
        if k == len(segments) - 1:  # the last one ends where the output ends
            at = len(printed) - len(segment)
            ok = at >= earliest and fits(segment, at) and (k > 0 or at == 0)
            return list(range(at, len(printed))) if ok else None
        for at in range(earliest, len(printed) if k > 0 else 1):
            if fits(segment, at):
                rest = place(k + 1, at + len(segment) + 1)  # "..." hides at least one line
                if rest is not None:
                    return list(range(at, at + len(segment))) + rest
        return None

    return place(0, 0)


def mismatches(found: list[Command], ran: Run) -> list[str]:
    """What the README says that the run did not print (empty: they agree)."""
    problems = []
    for command, printed in zip(found, ran.outputs, strict=True):
        if match(command.shown, printed) is None:
            problems.append(
                f"$ {command.text}\nREADME:\n  "
                + "\n  ".join(command.shown or ["(nothing)"])
                + "\nprinted:\n  "
                + "\n  ".join(printed or ["(nothing)"])
            )
    return problems


def write(found: list[Command], ran: Run) -> None:
    """Put the run's output into README.md in place of the shown lines (``...`` stay)."""
    lines = README.read_text().splitlines(keepends=True)
    for command, printed in zip(found, ran.outputs, strict=True):
        positions = match(command.shown, printed)
        if positions is None:
            raise SystemExit(f"the output of `{command.text}` does not fit the README's")
        kept = [
            at
            for at, text in zip(command.shown_at, command.shown, strict=True)
            if text.strip() != "..."
        ]
        for at, index in zip(kept, positions, strict=True):
            lines[at] = printed[index] + "\n"
    README.write_text("".join(lines))


def main(argv: list[str]) -> int:
    found = commands()
    with tempfile.TemporaryDirectory(prefix="gmmbo-readme-") as directory:
        ran = run(found, Path(directory))
        for command, printed, status in zip(found, ran.outputs, ran.statuses, strict=True):
            print(f"$ {command.text}   # exit {status}")
            print("\n".join(printed))
        print(ran.stderr, file=sys.stderr)
        if "--write" in argv:
            write(found, ran)
        problems = mismatches(found, ran)
    for problem in problems:
        print(problem, file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
