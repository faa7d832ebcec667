"""Session-wide settings and reporting.

Every ``gmmbo serve`` the tests start optimises at ``GMMBO_ACQUISITION_EFFORT=fast``, the
in-thread servers' ``FAST_ACQUISITION``, unless the run sets the variable itself: set here
for the session, so the servers that inherit the tests' ``GMMBO_*`` variables
(``LocalService``'s default, the benchmarks run as scripts) get it; the launchers that drop
them pass ``SERVE_EFFORT``. The full effort is the service's default, not the tests'.

The PostgreSQL cases (``@pytest.mark.postgres``) need ``GMMBO_TEST_POSTGRES_URL``; without
it they are skipped (``tests/service/conftest.py``). The header says so before the run, and
the summary counts them afterwards, with the variable to set.
"""

from __future__ import annotations

import os

import pytest

#: The acquisition effort of the servers the tests start as processes (a run with
#: ``GMMBO_ACQUISITION_EFFORT=default`` set gives them the service's full effort).
SERVE_EFFORT = {
    "GMMBO_ACQUISITION_EFFORT": os.environ.setdefault("GMMBO_ACQUISITION_EFFORT", "fast")
}

POSTGRES_URL_VARIABLE = "GMMBO_TEST_POSTGRES_URL"
EXAMPLE_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def pytest_report_header(config: pytest.Config) -> str:
    url = os.environ.get(POSTGRES_URL_VARIABLE)
    if url:
        return f"PostgreSQL tests: on {url.split('@')[-1]} ({POSTGRES_URL_VARIABLE})"
    return f"PostgreSQL tests: skipped; set {POSTGRES_URL_VARIABLE}={EXAMPLE_URL} to run them"


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    skipped = [
        report
        for report in terminalreporter.stats.get("skipped", [])
        if "postgres" in getattr(report, "keywords", {})
    ]
    if skipped and not os.environ.get(POSTGRES_URL_VARIABLE):
        terminalreporter.write_line(
            f"{len(skipped)} PostgreSQL tests were skipped: {POSTGRES_URL_VARIABLE} is not set "
            f"(e.g. {POSTGRES_URL_VARIABLE}={EXAMPLE_URL} make test)",
            yellow=True,
        )
