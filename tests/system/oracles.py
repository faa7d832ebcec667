"""The oracles of the system tests: what must hold of a gmmbo database after concurrent
workers, crashes (kill -9) and restarts, checked against ledgers of what the service
acknowledged.

``benchmarks.stress`` drives real ``gmmbo serve`` processes (``LocalService``) and calls
these checks after every run and every kill; ``tests/benchmarks/test_stress_quick.py`` runs
its quick version, and ``tests/system/test_oracles.py`` shows that each check fails on a
ledger or a database that is wrong. They live with the tests, not the benchmark, because
they are the tests' definition of correct; the benchmark only decides how hard to push.

Every check reads what is stored, by SQLAlchemy reflection (no model of the service's is
assumed), or what the API returned, as plain JSON-like dicts:

* ``dump_database`` / ``integrity_problems`` / ``consistency_problems``: the database as a
  crash left it (SQLite's own integrity checks; numbering, counters and statuses per study);
* ``check_concurrency``: workers' ledgers of acknowledged asks and tells against the stored
  trials (nothing lost, duplicated or changed; no two pending trials share a policy);
* ``Write`` / ``check_crash_ledger`` / ``unacknowledged_outcomes``: every acknowledged write
  stored as acknowledged, an unanswered one all there or not at all.
"""

from __future__ import annotations

import datetime as dt
import itertools
import json
import math
import sqlite3
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import MetaData, create_engine, select, text
from sqlalchemy.pool import NullPool

from gmmbo.service.storage.engine import normalise_database_url

__all__ = [
    "SAME_POLICY",
    "Write",
    "check_concurrency",
    "check_crash_ledger",
    "consistency_problems",
    "dump_database",
    "integrity_problems",
    "policy_distance",
    "unacknowledged_outcomes",
]

#: Two policies closer than this (largest absolute difference of their numbers) are the same.
SAME_POLICY = 1e-9


def _numbers(value: Any) -> list[float]:
    if isinstance(value, Mapping):
        return [x for key in sorted(value) for x in _numbers(value[key])]
    if isinstance(value, list | tuple):
        return [x for item in value for x in _numbers(item)]
    return [float(value)]


def policy_distance(a: Mapping[str, Any], b: Mapping[str, Any]) -> float:
    """Largest absolute difference between two policies' numbers (inf if shapes differ)."""
    xs, ys = _numbers(a), _numbers(b)
    if len(xs) != len(ys):
        return math.inf
    return max((abs(x - y) for x, y in zip(xs, ys, strict=True)), default=0.0)


# --------------------------------------------------------------------------------------------
# The database as it is: a dump, integrity and consistency
# --------------------------------------------------------------------------------------------


def dump_database(url: str) -> dict[str, list[dict[str, Any]]]:
    """Every row of every table (SQLAlchemy reflection, so no model is assumed)."""
    engine = create_engine(normalise_database_url(url), poolclass=NullPool)
    try:
        metadata = MetaData()
        metadata.reflect(engine)
        with engine.connect() as connection:
            return {
                name: [dict(row._mapping) for row in connection.execute(select(table))]
                for name, table in metadata.tables.items()
            }
    finally:
        engine.dispose()


def integrity_problems(url: str, kind: str) -> list[str]:
    """SQLite's own checks; on both backends, trials whose study does not exist."""
    problems: list[str] = []
    if kind == "sqlite":
        database = sqlite3.connect(url.removeprefix("sqlite:///"))
        try:
            (result,) = database.execute("PRAGMA integrity_check").fetchone()
            if result != "ok":
                problems.append(f"PRAGMA integrity_check: {result}")
            violations = database.execute("PRAGMA foreign_key_check").fetchall()
            if violations:
                problems.append(f"PRAGMA foreign_key_check: {violations[:5]}")
        finally:
            database.close()
    engine = create_engine(normalise_database_url(url), poolclass=NullPool)
    try:
        with engine.connect() as connection:
            orphans = connection.execute(
                text(
                    "SELECT count(*) FROM trials t LEFT JOIN studies s ON s.id = t.study_id "
                    "WHERE s.id IS NULL"
                )
            ).scalar_one()
    finally:
        engine.dispose()
    if orphans:
        problems.append(f"{orphans} trials belong to no study")
    return problems


def _json(value: Any) -> Any:
    """A JSON column as Python (SQLite may hand back text)."""
    return json.loads(value) if isinstance(value, str) else value


def consistency_problems(tables: Mapping[str, list[dict[str, Any]]]) -> list[str]:
    """What must hold of every study and its trials, as rows."""
    problems: list[str] = []
    by_study: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for trial in tables.get("trials", []):
        by_study[trial["study_id"]].append(trial)
    for study in tables.get("studies", []):
        sid = study["id"][:8]
        trials = sorted(by_study.get(study["id"], []), key=lambda t: t["number"])
        numbers = [t["number"] for t in trials]
        if numbers != list(range(len(trials))):
            problems.append(f"study {sid}: trial numbers are not 0..{len(trials) - 1}")
        if study["next_trial_number"] != len(trials):
            problems.append(
                f"study {sid}: next_trial_number {study['next_trial_number']} "
                f"but {len(trials)} trials"
            )
        # One version per ask transaction (a batch shares worker_id and created_at), per
        # attach and per finish of an asked trial.
        batches = {(t["worker_id"], str(t["created_at"])) for t in trials if t["source"] == "ask"}
        attached = sum(t["source"] == "attach" for t in trials)
        finished = sum(t["source"] == "ask" and t["status"] != "pending" for t in trials)
        if study["version"] != len(batches) + attached + finished:
            problems.append(
                f"study {sid}: version {study['version']} but {len(batches)} asks + "
                f"{attached} attaches + {finished} finished trials"
            )
        if study["model_state_version"] is not None and (
            study["model_state_version"] > study["version"]
        ):
            problems.append(f"study {sid}: model_state_version beyond version")
        metric = _json(study["spec"])["objective"]["metric"]
        for trial in trials:
            problems += _trial_problems(sid, metric, trial)
    return problems


def _trial_problems(sid: str, metric: str, trial: Mapping[str, Any]) -> list[str]:
    where = f"study {sid} trial {trial['number']}"
    values = _json(trial["values"])
    status = trial["status"]
    if status == "completed":
        if not isinstance(values, dict) or metric not in values:
            return [f"{where}: completed without the metric {metric!r}"]
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in values.values()):
            return [f"{where}: completed with a non-finite value"]
        if trial["finished_at"] is None:
            return [f"{where}: completed without finished_at"]
    elif status == "pending":
        if values is not None or trial["finished_at"] is not None:
            return [f"{where}: pending with values or finished_at"]
    elif status == "failed":
        if values is not None or trial["finished_at"] is None:
            return [f"{where}: failed with values, or without finished_at"]
    else:
        return [f"{where}: unknown status {status!r}"]
    if trial["source"] == "attach" and (status != "completed" or trial["worker_id"] is not None):
        return [f"{where}: an attached trial that is not completed, or has a worker"]
    return []


# --------------------------------------------------------------------------------------------
# Concurrent workers: ledgers of acknowledged asks and tells
# --------------------------------------------------------------------------------------------


def check_concurrency(
    ledgers: Sequence[Mapping[str, Any]],
    trials: Sequence[Mapping[str, Any]],
    study: Mapping[str, Any],
) -> dict[str, Any]:
    """Workers' ledgers against the stored trials and study: every acknowledged ask is
    exactly one stored trial (same id, number and policy), numbers are 0..n-1, every
    acknowledged tell is stored with the values sent and its repeat returned the same trial,
    no two trials pending at the same time got the same policy, the study's counters match
    its rows. Each check with its count of violations, and the asks' latencies.

    Args:
        ledgers: one per worker: ``asks`` (``trial_id``, ``number``, ``policy``,
            ``abandoned``, ``seconds``), ``tells`` (``trial_id``, ``values``, ``responses``)
            and ``errors`` (``call``).
        trials: the study's trials as the API returns them.
        study: the study as the API returns it.
    """
    stored = {t["id"]: t for t in trials}
    asks = [a for ledger in ledgers for a in ledger["asks"]]
    tells = [t for ledger in ledgers for t in ledger["tells"]]
    errors = [e for ledger in ledgers for e in ledger["errors"]]
    asked_ids = Counter(a["trial_id"] for a in asks)
    lost_asks = [a["trial_id"] for a in asks if a["trial_id"] not in stored]
    shared_trials = [tid for tid, n in asked_ids.items() if n > 1]
    mismatched = [
        a["trial_id"]
        for a in asks
        if a["trial_id"] in stored
        and (
            stored[a["trial_id"]]["number"] != a["number"]
            or policy_distance(stored[a["trial_id"]]["policy"], a["policy"]) > 0.0
        )
    ]
    unacknowledged = [tid for tid in stored if tid not in asked_ids]
    failed_asks = sum(e["call"] == "ask" for e in errors)
    numbers = sorted(t["number"] for t in trials)
    lost_tells = [
        t["trial_id"]
        for t in tells
        if stored.get(t["trial_id"], {}).get("status") != "completed"
        or stored[t["trial_id"]]["values"] != t["values"]
    ]
    repeats = [t for t in tells if len(t["responses"]) == 2]
    inconsistent_repeats = [
        t["trial_id"] for t in repeats if t["responses"][0] != t["responses"][1]
    ]
    abandoned = [a["trial_id"] for a in asks if a["abandoned"]]
    still_pending = sum(stored.get(tid, {}).get("status") == "pending" for tid in abandoned)
    same_policy_pairs = _same_policies_while_pending(trials)
    counts = Counter(t["status"] for t in trials)
    counters_ok = study["n_trials"] == len(trials) and study["n_completed"] == counts["completed"]
    checks = {
        "every acknowledged ask is one stored trial": not lost_asks and not shared_trials,
        "stored number and policy are the ones acknowledged": not mismatched,
        "no trial without an acknowledged ask (beyond failed asks)": (
            len(unacknowledged) <= failed_asks
        ),
        "numbers are 0..n-1": numbers == list(range(len(trials))),
        "every acknowledged tell is stored with its values": not lost_tells,
        "a repeated tell returns the same trial": not inconsistent_repeats,
        "no two trials pending at once share a policy": not same_policy_pairs,
        "study counters match the rows": counters_ok,
    }
    ask_seconds = sorted(a["seconds"] for a in asks)
    return {
        "passed": all(checks.values()),
        "checks": checks,
        "requests": len(asks) + len(errors) + sum(len(t["responses"]) for t in tells),
        "ask_seconds": {
            "p50": _quantile(ask_seconds, 0.5),
            "p95": _quantile(ask_seconds, 0.95),
            "max": ask_seconds[-1] if ask_seconds else None,
        },
        "asks_acknowledged": len(asks),
        "trials_stored": len(trials),
        "tells_acknowledged": len(tells),
        "tells_sent_twice": len(repeats),
        "abandoned": len(abandoned),
        "abandoned_still_pending": still_pending,
        "errors": errors,
        "lost": len(lost_asks) + len(lost_tells),
        "duplicated": len(shared_trials)
        + max(0, len(unacknowledged) - failed_asks)
        + (len(numbers) - len(set(numbers)))
        + len(same_policy_pairs),
        "mismatched": len(mismatched) + len(inconsistent_repeats),
        "same_policy_pairs_while_pending": same_policy_pairs,
        "status_counts": dict(counts),
    }


def _quantile(values: Sequence[float], q: float) -> float | None:
    """The ``q`` quantile of sorted ``values`` (nearest rank), ``None`` if empty."""
    if not values:
        return None
    return values[min(len(values) - 1, max(0, math.ceil(q * len(values)) - 1))]


def _same_policies_while_pending(trials: Sequence[Mapping[str, Any]]) -> list[list[int]]:
    """Pairs of trial numbers that were pending at the same time with the same policy."""

    def interval(t: Mapping[str, Any]) -> tuple[dt.datetime, dt.datetime]:
        created = dt.datetime.fromisoformat(t["created_at"])
        finished = t["finished_at"]
        end = (
            dt.datetime.fromisoformat(finished)
            if finished
            else dt.datetime.max.replace(tzinfo=dt.UTC)
        )
        return created, end

    pairs = []
    spans = [(t, *interval(t)) for t in trials]
    for (a, a0, a1), (b, b0, b1) in itertools.combinations(spans, 2):
        overlap = a0 < b1 and b0 < a1
        if overlap and policy_distance(a["policy"], b["policy"]) < SAME_POLICY:
            pairs.append([a["number"], b["number"]])
    return pairs


# --------------------------------------------------------------------------------------------
# Crashes: every write of the hammer, and what came back
# --------------------------------------------------------------------------------------------


@dataclass
class Write:
    """One write request of the hammer, and what came back."""

    kind: str  # "create", "ask", "tell", "attach"
    round: int
    study_id: str
    acked: bool = False
    outcome: str = "in flight"  # "acked", "refused <status>", or the transport error
    worker_id: str | None = None
    count: int = 0
    trial_id: str | None = None
    status: str | None = None
    values: dict[str, float] | None = None
    policy: dict[str, Any] | None = None
    response: Any = None


def unacknowledged_outcomes(
    tables: Mapping[str, list[dict[str, Any]]], writes: Sequence[Write]
) -> Counter[str]:
    """Of the writes whose answer never came: how many the database holds, whole, and how
    many it does not (a kill that lands between commit and response leaves the first)."""
    trials = {t["id"]: t for t in tables.get("trials", [])}
    workers = Counter(t["worker_id"] for t in trials.values())
    values = Counter(
        json.dumps(_json(t["values"]), sort_keys=True) for t in trials.values() if t["values"]
    )
    outcomes: Counter[str] = Counter()
    for write in writes:
        if write.acked or write.kind == "create":
            continue
        if write.kind == "ask":
            stored = workers[write.worker_id] == write.count
        elif write.kind == "attach":
            stored = values[json.dumps(write.values, sort_keys=True)] == 1
        else:
            row = trials.get(write.trial_id or "", {})
            stored = (row.get("status"), _json(row.get("values"))) == (write.status, write.values)
        outcomes["stored" if stored else "not stored"] += 1
    return outcomes


def check_crash_ledger(
    tables: Mapping[str, list[dict[str, Any]]], writes: Sequence[Write], metric: str
) -> dict[str, list[str]]:
    """Acknowledged writes stored as acknowledged; unacknowledged ones all or nothing.

    Attaches and tells are found by the value of ``metric`` they sent (each write sends a
    value no other sends)."""
    trials = {t["id"]: t for t in tables.get("trials", [])}
    studies = {s["id"] for s in tables.get("studies", [])}
    by_worker: dict[str | None, list[dict[str, Any]]] = defaultdict(list)
    by_value: dict[float, list[dict[str, Any]]] = defaultdict(list)
    for trial in trials.values():
        by_worker[trial["worker_id"]].append(trial)
        values = _json(trial["values"])
        if values:
            by_value[values[metric]].append(trial)
    told: dict[str | None, list[Write]] = defaultdict(list)
    for write in writes:
        if write.kind == "tell":
            told[write.trial_id].append(write)
    lost: list[str] = []
    duplicated: list[str] = []
    half: list[str] = []
    for write in writes:
        if write.kind == "create":
            if write.acked and write.study_id not in studies:
                lost.append(f"study {write.study_id}")
        elif write.kind == "ask":
            rows = by_worker.get(write.worker_id, [])
            if len(rows) > write.count:
                duplicated.append(f"ask {write.worker_id}: {len(rows)} trials for {write.count}")
            elif rows and len(rows) != write.count:
                half.append(f"ask {write.worker_id}: {len(rows)} of {write.count} trials")
            if write.acked:
                for trial in write.response["trials"]:
                    row = trials.get(trial["id"])
                    if row is None:
                        lost.append(f"asked trial {trial['id']}")
                    elif row["number"] != trial["number"] or policy_distance(
                        _json(row["policy"]), trial["policy"]
                    ):
                        lost.append(f"asked trial {trial['id']}: number or policy changed")
        elif write.kind == "tell" and write.trial_id in trials:
            row = trials[write.trial_id]
            stored = (row["status"], _json(row["values"]))
            if write.acked and stored != (write.status, write.values):
                lost.append(f"tell {write.trial_id}: stored {stored}")
            elif stored[0] != "pending" and not any(
                stored == (w.status, w.values) for w in told[write.trial_id]
            ):
                half.append(f"tell {write.trial_id}: stored {stored}, never sent")
        elif write.kind == "tell" and write.acked:
            lost.append(f"tell {write.trial_id}: the trial is gone")
        elif write.kind == "attach":
            assert write.values is not None and write.policy is not None
            rows = by_value.get(write.values[metric], [])
            if len(rows) > 1:
                duplicated.append(f"attach {write.values}: {len(rows)} trials")
            if write.acked and not rows:
                lost.append(f"attach {write.values}")
            for row in rows:
                if row["source"] != "attach" or policy_distance(_json(row["policy"]), write.policy):
                    half.append(f"attach {write.values}: stored differently")
    return {"lost": lost, "duplicated": duplicated, "half_written": half}
