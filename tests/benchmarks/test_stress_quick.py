"""``python -m benchmarks.stress --quick``: concurrent workers and kill -9 rounds against real
``gmmbo serve`` processes lose and duplicate nothing (by the oracles of
``tests/system/oracles.py``; ``tests/system/test_oracles.py`` shows that they do fail on a
ledger or a database that is wrong).

PostgreSQL is included when ``GMMBO_TEST_POSTGRES_URL`` names a server (as in
``tests/service/conftest.py``); without it the run is SQLite only, unless
``GMMBO_REQUIRE_POSTGRES=1`` (CI), which makes this test fail instead.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
POSTGRES_URL_VARIABLE = "GMMBO_TEST_POSTGRES_URL"
REQUIRE_POSTGRES_VARIABLE = "GMMBO_REQUIRE_POSTGRES"


def postgres_url() -> str | None:
    url = os.environ.get(POSTGRES_URL_VARIABLE)
    if not url and os.environ.get(REQUIRE_POSTGRES_VARIABLE) == "1":
        pytest.fail(f"{REQUIRE_POSTGRES_VARIABLE}=1 but {POSTGRES_URL_VARIABLE} is not set")
    return url or None


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], str, bool]:
    out = tmp_path_factory.mktemp("stress")
    url = postgres_url()
    command = [sys.executable, "-m", "benchmarks.stress", "--quick", "--out", str(out)]
    command += ["--postgres-url", url, "--require-postgres"] if url else ["--no-postgres"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    report: dict[str, Any] = json.loads((out / "stress.json").read_text())
    return report, result.stdout, url is not None


def test_nothing_is_lost_or_duplicated(quick_run: tuple[dict[str, Any], str, bool]) -> None:
    report, _, _ = quick_run
    assert report["totals"]["lost"] == 0
    assert report["totals"]["duplicated"] == 0
    assert report["totals"]["passed"] is True


def test_concurrency_checks_pass_on_every_configuration(
    quick_run: tuple[dict[str, Any], str, bool],
) -> None:
    report, _, with_postgres = quick_run
    expected = ["sqlite"] + (["postgresql", "postgresql-2-replicas"] if with_postgres else [])
    assert [r["config"] for r in report["concurrency"]] == expected
    for result in report["concurrency"]:
        assert all(result["checks"].values()), result["checks"]
        assert result["integrity"] == [] and result["consistency"] == []
        # 3 workers x 4 cycles; 10 % abandoned and 10 % of the tells sent twice (at least 1).
        assert result["asks_acknowledged"] == result["trials_stored"] == 12
        assert result["abandoned"] == result["abandoned_still_pending"] == 1
        assert result["tells_acknowledged"] == 11 and result["tells_sent_twice"] == 1
        assert result["errors"] == [] and result["worker_processes_failed"] == []
    assert report["concurrency"][-1]["replicas"] == (2 if with_postgres else 1)


def test_every_kill_round_recovers_everything(
    quick_run: tuple[dict[str, Any], str, bool],
) -> None:
    report, stdout, with_postgres = quick_run
    assert [r["backend"] for r in report["crash"]] == ["sqlite"] + ["postgresql"] * with_postgres
    for result in report["crash"]:
        assert result["rounds"] == result["kills"] == 1
        assert result["writes_acknowledged"] > 0
        assert result["lost"] == result["duplicated"] == result["half_written_count"] == 0
        assert result["integrity_count"] == result["consistency_count"] == 0
        assert result["numbering_continued"] == 1
        assert result["refused"] == []
        # Each thread's last write went unanswered; the database holds it whole or not at all.
        unanswered = result["unanswered_stored"] + result["unanswered_not_stored"]
        assert unanswered == result["unacknowledged"] > 0
    assert "| backend | rounds | kills |" in stdout
    assert "lost 0, duplicated 0" in stdout
