"""Retries: only where repeating a request is safe, and then they leave no duplicates.

A dropped response is the interesting case: the service has acted and committed, the client
does not know. ``DropResponse`` forwards the request to the real service, then raises instead
of returning the answer; the trial counts are read back from the service.
"""

from __future__ import annotations

import asyncio
import random
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from gmmbo.client import (
    AsyncClient,
    Client,
    ConnectError,
    InvalidInputError,
    NetworkError,
    NotFoundError,
    RequestTimeoutError,
    RetryPolicy,
    ServerError,
    UnavailableError,
    UnexpectedResponseError,
)
from gmmbo.client.schema import StudyPublic
from gmmbo.commands.local_service import LocalService, free_port
from tests.client.conftest import API_KEY, FAST_RETRIES, tiny_policy, tiny_space
from tests.client.transports import (
    AsyncNotSent,
    Counting,
    DropResponse,
    FakeStatus,
    NotSent,
    on,
)


@pytest.fixture
def reader(service: LocalService) -> Iterator[Client]:
    """A plain client to read the service's state with."""
    with Client(service.url, api_key=API_KEY) as c:
        yield c


def _client(service: LocalService, transport: httpx.BaseTransport) -> Client:
    return Client(service.url, api_key=API_KEY, retries=FAST_RETRIES, transport=transport)


@pytest.mark.parametrize(
    "error", [httpx.ReadError, httpx.ReadTimeout, httpx.RemoteProtocolError], ids=str
)
def test_a_retried_ask_yields_one_trial(
    service: LocalService, reader: Client, study: StudyPublic, error: type[httpx.TransportError]
) -> None:
    transport = DropResponse(on("POST", "/ask"), error=error)
    with _client(service, transport) as client:
        trials = client.ask(study.id, worker_id="robot-1")
    assert transport.faked == 1
    assert transport.count("POST", "/ask") == 2  # dropped once, then retried
    on_server = reader.trials(study.id)
    assert len(on_server) == 1
    assert reader.get_study(study.id).n_trials == 1
    assert [t.id for t in trials] == [on_server[0].id]


def test_a_retried_tell_yields_one_result(
    service: LocalService, reader: Client, study: StudyPublic
) -> None:
    (trial,) = reader.ask(study.id, worker_id="robot-1")
    transport = DropResponse(on("POST", "/tell"))
    with _client(service, transport) as client:
        told = client.tell(study.id, trial.id, {"cost": 0.25})
    assert transport.count("POST", "/tell") == 2
    first, retry = transport.requests
    assert first.headers["Idempotency-Key"] == retry.headers["Idempotency-Key"]
    assert (told.id, told.status, told.values) == (trial.id, "completed", {"cost": 0.25})
    on_server = reader.trials(study.id)
    assert [(t.id, t.status, t.values) for t in on_server] == [
        (trial.id, "completed", {"cost": 0.25})
    ]
    assert reader.get_study(study.id).n_completed == 1


def test_a_retried_failed_tell_yields_one_failure(
    service: LocalService, reader: Client, study: StudyPublic
) -> None:
    (trial,) = reader.ask(study.id, worker_id="robot-1")
    transport = DropResponse(on("POST", "/tell"))
    with _client(service, transport) as client:
        assert client.tell(study.id, trial.id, failed=True).status == "failed"
    assert [t.status for t in reader.trials(study.id)] == ["failed"]


def test_an_ask_without_worker_id_is_not_retried_after_a_drop(
    service: LocalService, reader: Client, study: StudyPublic
) -> None:
    transport = DropResponse(on("POST", "/ask"))
    with _client(service, transport) as client, pytest.raises(NetworkError) as info:
        client.ask(study.id)  # a retry would create a second trial
    assert isinstance(info.value.__cause__, httpx.ReadError)
    assert transport.count("POST", "/ask") == 1
    assert reader.get_study(study.id).n_trials == 1  # the service did create one


def test_create_study_is_not_retried_after_a_drop(service: LocalService, reader: Client) -> None:
    transport = DropResponse(on("POST", "/v1/studies"))
    with _client(service, transport) as client, pytest.raises(NetworkError):
        client.create_study("once", tiny_space())
    assert transport.count("POST", "/v1/studies") == 1
    assert [s.name for s in reader.list_studies()].count("once") == 1


@pytest.mark.parametrize("error", [httpx.ReadError, httpx.ReadTimeout], ids=str)
def test_a_retried_attach_yields_one_trial(
    service: LocalService, reader: Client, study: StudyPublic, error: type[httpx.TransportError]
) -> None:
    transport = DropResponse(on("POST", "/trials"), error=error)
    with _client(service, transport) as client:
        attached = client.attach(study.id, tiny_policy(), {"cost": 1.0})
    assert transport.faked == 1
    first, retry = [r for r in transport.requests if r.url.path.endswith("/trials")]
    assert first.headers["Idempotency-Key"] == retry.headers["Idempotency-Key"]
    assert [t.id for t in reader.trials(study.id)] == [attached.id]
    assert reader.get_study(study.id).n_trials == 1


def test_every_call_gets_its_own_key_and_a_given_key_dedupes_calls(
    service: LocalService, reader: Client, study: StudyPublic
) -> None:
    transport = Counting()
    with _client(service, transport) as client:
        one = client.attach(study.id, tiny_policy(0.1), {"cost": 1.0})
        two = client.attach(study.id, tiny_policy(0.1), {"cost": 1.0})
        mine = client.attach(study.id, tiny_policy(0.2), {"cost": 2.0}, idempotency_key="run-7")
        again = client.attach(study.id, tiny_policy(0.2), {"cost": 2.0}, idempotency_key="run-7")
        with pytest.raises(ValueError, match="idempotency_key"):
            client.attach(study.id, tiny_policy(), {"cost": 1.0}, idempotency_key="a b")
    keys = [r.headers["Idempotency-Key"] for r in transport.requests]
    assert len(keys) == 4 and keys[0] != keys[1] and keys[2:] == ["run-7", "run-7"]
    assert one.id != two.id and mine.id == again.id
    assert reader.get_study(study.id).n_trials == 3


def test_a_key_reused_for_another_request_is_invalid_input(
    service: LocalService, study: StudyPublic
) -> None:
    with _client(service, Counting()) as client:
        client.attach(study.id, tiny_policy(0.1), {"cost": 1.0}, idempotency_key="reused")
        with pytest.raises(InvalidInputError) as info:
            client.attach(study.id, tiny_policy(0.1), {"cost": 9.0}, idempotency_key="reused")
    assert (info.value.field, info.value.code) == ("Idempotency-Key", "idempotency_key_reused")


def test_a_timeout_is_raised_as_such_when_not_retried(service: LocalService) -> None:
    transport = DropResponse(on("POST", "/v1/studies"), error=httpx.ReadTimeout)
    with _client(service, transport) as client, pytest.raises(RequestTimeoutError):
        client.create_study("slow", tiny_space())


def test_a_retried_delete_that_finds_the_study_gone_succeeds(
    service: LocalService, reader: Client
) -> None:
    doomed = reader.create_study("doomed", tiny_space())
    transport = DropResponse(on("DELETE", f"/v1/studies/{doomed.id}"))
    with _client(service, transport) as client:
        client.delete_study(doomed.id)  # no error: the first attempt deleted it
        assert transport.count("DELETE", doomed.id) == 2
        with pytest.raises(NotFoundError):  # a first-attempt 404 still is one
            client.delete_study(doomed.id)
    with pytest.raises(NotFoundError):
        reader.get_study(doomed.id)


@pytest.mark.parametrize("times", [1, 3], ids=["once", "every-retry-but-the-last"])
def test_a_delete_whose_earlier_attempts_were_never_sent_reports_the_404(
    service: LocalService, reader: Client, times: int
) -> None:
    """Only an attempt that may have reached the service can have deleted the study: after
    connect errors alone, the retry's 404 is the service's answer (no such study)."""
    gone = reader.create_study("gone", tiny_space())
    reader.delete_study(gone.id)
    transport = NotSent(on("DELETE", gone.id), times=times)
    with _client(service, transport) as client, pytest.raises(NotFoundError):
        client.delete_study(gone.id)
    assert transport.faked == times
    assert transport.count("DELETE", gone.id) == times + 1  # retried until it was answered


def test_a_delete_after_a_connect_error_then_a_drop_is_done(
    service: LocalService, reader: Client
) -> None:
    """Never sent, then sent and its answer lost: the second attempt did it."""
    doomed = reader.create_study("doomed", tiny_space())

    class NotSentThenDropped(DropResponse):
        def handle_request(self, request: httpx.Request) -> httpx.Response:
            if len(self.requests) == 0:
                self.requests.append(request)
                raise httpx.ConnectError("the connection could not be opened", request=request)
            return super().handle_request(request)

    transport = NotSentThenDropped(on("DELETE", doomed.id))
    with _client(service, transport) as client:
        client.delete_study(doomed.id)
    assert transport.count("DELETE", doomed.id) == 3
    with pytest.raises(NotFoundError):
        reader.get_study(doomed.id)


def test_an_async_delete_whose_first_attempt_was_never_sent_reports_the_404(
    service: LocalService, reader: Client
) -> None:
    gone = reader.create_study("gone", tiny_space())
    reader.delete_study(gone.id)
    transport = AsyncNotSent(on("DELETE", gone.id))

    async def delete() -> None:
        async with AsyncClient(
            service.url, api_key=API_KEY, retries=FAST_RETRIES, transport=transport
        ) as client:
            await client.delete_study(gone.id)

    with pytest.raises(NotFoundError):
        asyncio.run(delete())
    assert transport.count("DELETE", gone.id) == 2


def test_503_is_retried(service: LocalService, reader: Client, study: StudyPublic) -> None:
    transport = FakeStatus(on("POST", "/ask"), times=2, status=503)
    with _client(service, transport) as client:
        (trial,) = client.ask(study.id, worker_id="robot-1")
    assert transport.count("POST", "/ask") == 3
    assert [t.id for t in reader.trials(study.id)] == [trial.id]


def test_503_is_raised_once_the_attempts_are_used_up(
    service: LocalService, study: StudyPublic
) -> None:
    transport = FakeStatus(on("GET", "/trials"), times=99, headers={"Retry-After": "0"})
    with _client(service, transport) as client, pytest.raises(UnavailableError) as info:
        client.trials(study.id)
    assert transport.count("GET", "/trials") == FAST_RETRIES.max_attempts
    assert (info.value.status, info.value.retry_after) == (503, 0.0)


def test_503_on_a_creating_call_is_not_retried(service: LocalService) -> None:
    transport = FakeStatus(on("POST", "/v1/studies"), times=1)
    with _client(service, transport) as client, pytest.raises(UnavailableError):
        client.create_study("once", tiny_space())
    assert transport.count("POST", "/v1/studies") == 1


@pytest.mark.parametrize(
    ("status", "code"), [(400, "bad_request"), (409, "conflict"), (429, "too_many"), (500, "bug")]
)
def test_other_error_statuses_are_not_retried(
    service: LocalService, study: StudyPublic, status: int, code: str
) -> None:
    transport = FakeStatus(on("GET", "/trials"), times=99, status=status, code=code, headers={})
    with _client(service, transport) as client, pytest.raises(Exception) as info:
        client.trials(study.id)
    assert transport.count("GET", "/trials") == 1
    assert getattr(info.value, "code", None) == code
    assert isinstance(info.value, ServerError) == (status >= 500)


def test_a_refused_connection_to_a_service_never_reached_fails_at_once() -> None:
    """Nothing listens there: retrying cannot help, and the message asks the question."""
    transport = Counting()
    url = f"http://127.0.0.1:{free_port()}"
    client = Client(url, retries=FAST_RETRIES, transport=transport)
    with client, pytest.raises(ConnectError) as info:
        client.list_studies()
    assert isinstance(info.value.__cause__, httpx.ConnectError)
    assert len(transport.requests) == 1
    assert str(info.value) == (
        f"GET {url}/v1/studies: connection refused: is `gmmbo serve` running at {url}?"
    )


def test_a_refused_connection_after_the_service_answered_is_retried(tmp_path: Path) -> None:
    """Once the service has answered, a refusal is a restart: retried, creating calls too
    (the request was not sent)."""
    transport = Counting()
    with LocalService(tmp_path) as gone:
        client = Client(gone.url, retries=FAST_RETRIES, transport=transport)
        client.list_studies()
    with client, pytest.raises(ConnectError) as info:
        client.create_study("nowhere", tiny_space())
    assert len(transport.requests) == 1 + FAST_RETRIES.max_attempts
    assert info.value.request.url.path == "/v1/studies"
    assert "is `gmmbo serve` running at" in str(info.value)


def test_retries_zero_means_one_attempt() -> None:
    transport = Counting()
    client = Client(f"http://127.0.0.1:{free_port()}", retries=0, transport=transport)
    with client, pytest.raises(ConnectError):
        client.list_studies()
    assert len(transport.requests) == 1


def test_a_success_that_is_not_the_schema_is_an_unexpected_response() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, json={"studies": "not a list"})

    client = Client("http://gmmbo.invalid", transport=httpx.MockTransport(handler))
    with client, pytest.raises(UnexpectedResponseError) as info:
        client.list_studies()
    assert info.value.response.status_code == 200


def test_an_error_without_the_error_body_keeps_its_status() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(502, text="<html>Bad Gateway</html>")

    client = Client("http://gmmbo.invalid", transport=httpx.MockTransport(handler))
    with client, pytest.raises(ServerError) as info:
        client.list_studies()
    assert (info.value.status, info.value.code) == (502, "http_error")
    assert "Bad Gateway" in info.value.detail


def test_backoff_doubles_up_to_its_cap_with_jitter_below() -> None:
    policy = RetryPolicy(max_attempts=10, backoff=0.5, max_backoff=4.0, jitter=0.5)
    rng = random.Random(0)
    for retry, full in [(1, 0.5), (2, 1.0), (3, 2.0), (4, 4.0), (5, 4.0), (9, 4.0)]:
        waits = [policy.delay(retry, None, rng) for _ in range(200)]
        assert all(full * 0.5 <= w <= full for w in waits)
        assert max(waits) - min(waits) > 0.2 * full  # jittered, not constant


def test_backoff_honours_retry_after_up_to_the_cap() -> None:
    policy = RetryPolicy(backoff=0.1, max_backoff=5.0)
    rng = random.Random(1)
    assert policy.delay(1, 2.0, rng) >= 2.0
    assert policy.delay(1, 60.0, rng) == 5.0


@pytest.mark.parametrize("bad", [{"max_attempts": 0}, {"backoff": -1.0}, {"jitter": 1.5}], ids=str)
def test_a_bad_retry_policy_is_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        RetryPolicy(**bad)  # type: ignore[arg-type]
