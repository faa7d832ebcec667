"""Studies you can find again: ``Study.create(..., load_if_exists=True)``, ``Study.load(client,
name)`` and ``gmmbo studies list | show | delete``, against the session's real service."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from gmmbo.client import (
    AmbiguousStudyNameError,
    Client,
    ConflictError,
    NotFoundError,
    Study,
    StudyPublic,
    TrialPublic,
)
from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY, tiny_policy, tiny_space

ROOT = Path(__file__).resolve().parents[2]


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def gmmbo_studies(service: LocalService, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "GMMBO_URL": service.url, "GMMBO_API_KEY": API_KEY}
    return subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", "studies", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=env,
    )


# ------------------------------------------------------------------------------ the SDK


def test_running_the_program_twice_continues_one_study(client: Client) -> None:
    name = unique("reach-x")
    first = Study.create(client, name, tiny_space(), n_initial=3, load_if_exists=True)
    (trial,) = first.ask(worker_id="robot-1")
    first.tell(trial, 0.5)

    second = Study.create(client, name, tiny_space(), n_initial=5, load_if_exists=True)

    assert second.id == first.id
    assert second.info.n_completed == 1 and second.info.n_initial == 3
    assert [s.id for s in client.list_studies(name=name)] == [first.id]


def test_load_if_exists_refuses_a_study_that_optimises_something_else(client: Client) -> None:
    name = unique("reach-x")
    created = Study.create(client, name, tiny_space(), metric="cost", kernel="euclidean")
    with pytest.raises(ConflictError) as info:
        Study.create(client, name, tiny_space(), metric="f2", load_if_exists=True)
    assert info.value.code == "study_exists"
    assert "objective.metric ('cost', not 'f2')" in info.value.detail
    assert "kernel ('euclidean', not 'auto')" in info.value.detail
    assert created.id in str(info.value)


def test_load_finds_a_study_by_name_or_by_id(client: Client) -> None:
    name = unique("reach")
    created = Study.create(client, name, tiny_space())
    assert Study.load(client, name).info == created.info
    assert Study.load(client, created.id).info == created.info


def test_load_of_an_unknown_name_says_neither_matched(client: Client) -> None:
    with pytest.raises(NotFoundError, match="no study is called 'nobody-here' or has that id"):
        Study.load(client, "nobody-here")


def test_load_of_a_shared_name_lists_the_ids(client: Client) -> None:
    name = unique("twice")
    ids = [Study.create(client, name, tiny_space()).id for _ in range(2)]
    with pytest.raises(AmbiguousStudyNameError) as info:
        Study.load(client, name)
    assert [s.id for s in info.value.studies] == ids
    assert all(study_id in str(info.value) for study_id in ids)


# ------------------------------------------------------------------------- the command


def test_studies_list_json_holds_the_created_study(service: LocalService, client: Client) -> None:
    created = client.create_study(unique("listed"), tiny_space(), n_initial=3)
    result = gmmbo_studies(service, "list", "--json")
    assert result.returncode == 0, result.stderr
    listed = [StudyPublic.model_validate(s) for s in json.loads(result.stdout)]
    assert created.id in [s.id for s in listed]

    text = gmmbo_studies(service, "list")
    assert text.returncode == 0, text.stderr
    (row,) = [line for line in text.stdout.splitlines() if line.startswith(created.id)]
    assert created.name in row and "cost (minimize)" in row and "0/0" in row


def test_studies_show_reports_the_trials_and_the_best(
    service: LocalService, client: Client
) -> None:
    study = Study.create(client, unique("shown"), tiny_space(), metric="f2", n_initial=3)
    study.attach(tiny_policy(0.3, 0.7), {"f2": 0.125, "f1": 2.0})
    study.attach(tiny_policy(0.9, 0.1), {"f2": 0.5, "f1": 1.0})
    study.ask(worker_id="robot-1")

    as_json = gmmbo_studies(service, "show", study.name, "--json")
    assert as_json.returncode == 0, as_json.stderr
    body = json.loads(as_json.stdout)
    assert StudyPublic.model_validate(body["study"]).id == study.id
    assert TrialPublic.model_validate(body["best_trial"]).values == {"f2": 0.125, "f1": 2.0}

    text = gmmbo_studies(service, "show", study.id)
    assert text.returncode == 0, text.stderr
    assert "trials     3: 2 completed, 1 pending, 0 failed" in text.stdout
    seed = f"seed {study.info.seed}" if study.info.seed is not None else "seed from the id"
    assert f"design     3 trials (the space's centre, then Sobol points), {seed}" in text.stdout
    assert "best       trial 0: f2 = 0.125 (f1 = 2)" in text.stdout


def test_studies_delete_by_name_and_all_of_a_shared_name(
    service: LocalService, client: Client
) -> None:
    single = client.create_study(unique("doomed"), tiny_space())
    result = gmmbo_studies(service, "delete", single.name, "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout) == {"deleted": [{"id": single.id, "name": single.name}]}
    with pytest.raises(NotFoundError):
        client.get_study(single.id)

    name = unique("doubled")
    ids = [client.create_study(name, tiny_space()).id for _ in range(2)]
    refused = gmmbo_studies(service, "delete", name)
    assert refused.returncode == 1
    assert refused.stderr.count("\n") == 1 and "2 studies are called" in refused.stderr
    assert len(client.list_studies(name=name)) == 2  # nothing deleted
    everything = gmmbo_studies(service, "delete", name, "--all")
    assert everything.returncode == 0, everything.stderr
    assert all(f"deleted study {study_id}" in everything.stdout for study_id in ids)
    assert client.list_studies(name=name) == []


def test_studies_show_of_an_unknown_name_is_one_line(service: LocalService) -> None:
    result = gmmbo_studies(service, "show", "nobody-here")
    assert result.returncode == 1
    assert result.stderr == (
        "gmmbo studies show: 404 not_found: no study is called 'nobody-here' or has that id\n"
    )
