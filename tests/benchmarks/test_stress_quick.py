"""``python -m benchmarks.stress --quick``: concurrent workers and kill -9 rounds against real
``gmmbo serve`` processes lose and duplicate nothing; and the checks it relies on do fail
on a ledger or a database that is wrong.

PostgreSQL is included when ``GMMBO_TEST_POSTGRES_URL`` names a server (as in
``tests/service/conftest.py``); without it the run is SQLite only, unless
``GMMBO_REQUIRE_POSTGRES=1`` (CI), which makes this test fail instead.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from benchmarks.stress import (
    Write,
    check_concurrency,
    check_crash_ledger,
    consistency_problems,
    random_policy,
)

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


# ----------------------------------------------------------------- the checks can fail


def _trial(number: int, policy: dict[str, Any], finished: str | None = None) -> dict[str, Any]:
    return {
        "id": f"t{number}",
        "number": number,
        "status": "completed" if finished else "pending",
        "policy": policy,
        "values": {"cost": 1.0} if finished else None,
        "created_at": f"2026-01-01T00:00:0{number}+00:00",
        "finished_at": finished,
    }


def test_concurrency_checks_catch_a_lost_ask_a_gap_and_a_shared_policy() -> None:
    rng = random.Random(0)
    a, b = random_policy(rng), random_policy(rng)
    trials = [_trial(0, a), _trial(2, a), _trial(3, b)]  # number 1 missing; 0 and 2 alike
    ask = {"trial_id": "t9", "number": 1, "policy": b, "abandoned": True, "seconds": 0.1}
    ledger = {"asks": [ask], "tells": [], "errors": []}
    study = {"n_trials": 3, "n_completed": 0}

    result = check_concurrency([ledger], trials, study)

    checks = result["checks"]
    assert not checks["every acknowledged ask is one stored trial"]
    assert not checks["numbers are 0..n-1"]
    assert not checks["no two trials pending at once share a policy"]
    assert not checks["no trial without an acknowledged ask (beyond failed asks)"]
    assert result["lost"] == 1 and result["same_policy_pairs_while_pending"] == [[0, 2]]
    assert result["passed"] is False


def test_consistency_and_ledger_checks_catch_what_a_crash_could_leave() -> None:
    policy = random_policy(random.Random(1))
    study_id = "s" * 32
    study: dict[str, Any] = {
        "id": study_id,
        "next_trial_number": 3,
        "version": 5,
        "model_state_version": None,
        "spec": {"objective": {"metric": "cost"}},
    }
    rows = [
        {
            "id": f"t{n}",
            "study_id": study_id,
            "number": n,
            "status": "pending",
            "worker_id": "w",
            "policy": policy,
            "values": None,
            "source": "ask",
            "created_at": "same batch",
            "finished_at": None,
        }
        for n in (0, 1)
    ]
    tables = {"studies": [study], "trials": rows}

    problems = consistency_problems(tables)

    assert any("next_trial_number 3 but 2 trials" in p for p in problems)
    assert any("version 5 but 1 asks" in p for p in problems)
    half = Write("ask", 0, study_id, worker_id="w", count=3)  # 2 of 3 trials stored
    acked = Write("attach", 0, study_id, acked=True, policy=policy, values={"cost": 7.5})
    found = check_crash_ledger(tables, [half, acked])
    assert found["half_written"] == ["ask w: 2 of 3 trials"]
    assert found["lost"] == ["attach {'cost': 7.5}"]
