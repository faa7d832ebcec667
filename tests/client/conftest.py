"""The client's tests run against a real ``gmmbo serve`` on loopback.

One keyed service per session (``GMMBO_API_KEYS``), started as a child process by
``gmmbo.commands.local_service.LocalService`` on a SQLite file in the session's temporary directory.
Its GP fits run in a thread (``GMMBO_GP_FIT_MODE=thread``: no second process to spawn) and
its body limit is 64 KiB, so that a 413 is cheap to provoke. Studies are tiny: K = 2
components in D = 2 dimensions, diagonal covariances, 3 Sobol trials.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from gmmbo.client import Client, RetryPolicy
from gmmbo.client.schema import GMMPolicy, SpaceSpec, StudyPublic
from gmmbo.commands.local_service import LocalService
from tests.client.transports import Counting

API_KEY = "client-tests-" + "k" * 24
MAX_BODY_BYTES = 65536
#: Retries without the waiting: the tests count attempts, not seconds.
FAST_RETRIES = RetryPolicy(max_attempts=4, backoff=0.005, max_backoff=0.02)


def tiny_space() -> SpaceSpec:
    return SpaceSpec(
        n_components=2,
        n_dims=2,
        mean_bounds=[[0.0, 1.0], [0.0, 1.0]],
        std_bounds=[0.05, 0.3],
        covariance="diagonal",
        weights="equal",
    )


def tiny_policy(x: float = 0.5, y: float = 0.5) -> GMMPolicy:
    """A policy inside ``tiny_space()`` with component 0's mean at ``(x, y)``."""
    return GMMPolicy(
        weights=[0.5, 0.5],
        means=[[x, y], [0.2, 0.8]],
        covariances=[[[0.01, 0.0], [0.0, 0.01]], [[0.02, 0.0], [0.0, 0.02]]],
    )


def cost_of(policy: GMMPolicy) -> float:
    """A cost that depends on component 0's mean: its squared distance from (0.3, 0.7)."""
    x, y = policy.means[0]
    return (x - 0.3) ** 2 + (y - 0.7) ** 2


@pytest.fixture(scope="session")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalService]:
    env = {
        "GMMBO_API_KEYS": API_KEY,
        "GMMBO_MAX_BODY_BYTES": str(MAX_BODY_BYTES),
        "GMMBO_GP_FIT_MODE": "thread",
    }
    with LocalService(tmp_path_factory.mktemp("service"), env=env) as running:
        yield running


@pytest.fixture
def transport() -> Counting:
    return Counting()


@pytest.fixture
def client(service: LocalService, transport: Counting) -> Iterator[Client]:
    with Client(service.url, api_key=API_KEY, retries=FAST_RETRIES, transport=transport) as c:
        yield c


@pytest.fixture
def study(client: Client) -> StudyPublic:
    return client.create_study("tiny", tiny_space(), n_initial=3, seed=0)
