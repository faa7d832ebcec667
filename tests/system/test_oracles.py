"""The system tests' oracles fail on a ledger or a database that is wrong: each check is
fed the violation it exists for (``benchmarks.stress`` and its quick test rely on them
passing only when nothing is lost, duplicated or half-written)."""

from __future__ import annotations

import random
import sqlite3
from pathlib import Path
from typing import Any

from benchmarks.stress import random_policy
from tests.system.oracles import (
    Write,
    check_concurrency,
    check_crash_ledger,
    consistency_problems,
    dump_database,
    integrity_problems,
    unacknowledged_outcomes,
)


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
    found = check_crash_ledger(tables, [half, acked], metric="cost")
    assert found["half_written"] == ["ask w: 2 of 3 trials"]
    assert found["lost"] == ["attach {'cost': 7.5}"]


def test_concurrency_checks_pass_on_a_consistent_run_and_catch_a_lost_or_changed_tell() -> None:
    rng = random.Random(2)
    a, b = random_policy(rng), random_policy(rng)
    trials = [_trial(0, a, finished="2026-01-01T00:00:05+00:00"), _trial(1, b)]
    asks = [
        {"trial_id": "t0", "number": 0, "policy": a, "abandoned": False, "seconds": 0.1},
        {"trial_id": "t1", "number": 1, "policy": b, "abandoned": True, "seconds": 0.2},
    ]
    response = {"id": "t0", "status": "completed", "values": {"cost": 1.0}}
    tell = {"trial_id": "t0", "values": {"cost": 1.0}, "responses": [response, response]}
    study = {"n_trials": 2, "n_completed": 1}

    fine = check_concurrency([{"asks": asks, "tells": [tell], "errors": []}], trials, study)
    assert fine["passed"] is True and fine["lost"] == fine["duplicated"] == 0
    assert fine["abandoned_still_pending"] == 1 and fine["tells_sent_twice"] == 1

    changed = {**tell, "responses": [response, {**response, "values": {"cost": 2.0}}]}
    lost = {"trial_id": "t1", "values": {"cost": 3.0}, "responses": [response]}
    ledger = {"asks": asks, "tells": [changed, lost], "errors": []}
    wrong = check_concurrency([ledger], trials, {"n_trials": 2, "n_completed": 2})
    checks = wrong["checks"]
    assert not checks["every acknowledged tell is stored with its values"]
    assert not checks["a repeated tell returns the same trial"]
    assert not checks["study counters match the rows"]
    assert wrong["lost"] == 1 and wrong["mismatched"] == 1 and wrong["passed"] is False


def test_integrity_problems_finds_trials_of_no_study_in_a_real_sqlite_file(
    tmp_path: Path,
) -> None:
    path = tmp_path / "broken.db"
    database = sqlite3.connect(path)
    database.executescript(
        "CREATE TABLE studies (id TEXT PRIMARY KEY);"
        "CREATE TABLE trials (id TEXT PRIMARY KEY, study_id TEXT);"
        "INSERT INTO studies VALUES ('s1');"
        "INSERT INTO trials VALUES ('t1', 's1'), ('t2', 'gone');"
    )
    database.commit()
    database.close()
    url = f"sqlite:///{path}"

    assert integrity_problems(url, "sqlite") == ["1 trials belong to no study"]
    assert dump_database(url)["trials"] == [
        {"id": "t1", "study_id": "s1"},
        {"id": "t2", "study_id": "gone"},
    ]


def test_unanswered_writes_are_counted_stored_whole_or_not_stored() -> None:
    rows: list[dict[str, Any]] = [
        {"id": "t0", "worker_id": "w1", "status": "completed", "values": '{"cost": 0.5}'},
        {"id": "t1", "worker_id": "w2", "status": "pending", "values": None},
    ]
    tables: dict[str, list[dict[str, Any]]] = {"studies": [], "trials": rows}
    writes = [
        Write("ask", 0, "s", worker_id="w2", count=1),  # its one trial is there: stored
        Write("ask", 0, "s", worker_id="w3", count=2),  # nothing: not stored
        Write("tell", 0, "s", trial_id="t0", status="completed", values={"cost": 0.5}),
        Write("tell", 0, "s", trial_id="t1", status="completed", values={"cost": 0.7}),
        Write("ask", 0, "s", acked=True, worker_id="w1", count=1),  # answered: not counted
    ]

    assert unacknowledged_outcomes(tables, writes) == {"stored": 2, "not stored": 2}
