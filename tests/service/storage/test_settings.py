"""``gmmbo.service.settings.Settings``: defaults, ``GMMBO_*`` variables, and clear refusals."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import SecretStr, ValidationError

from gmmbo.service.bo.suggest import FAST_ACQUISITION, AcquisitionSettings
from gmmbo.service.settings import Settings, get_settings
from tests.service.api.live_server import live_server, service_settings

GOOD_KEY = "k" * 24


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in Settings.model_fields:
        monkeypatch.delenv(f"GMMBO_{name.upper()}", raising=False)


def test_defaults() -> None:
    settings = Settings()

    assert settings.database_url == "sqlite:///./gmmbo.db"
    assert (settings.host, settings.port, settings.log_level) == ("127.0.0.1", 8000, "info")
    assert settings.max_body_bytes == 1024 * 1024
    assert (settings.max_ask_count, settings.max_pending_per_study) == (64, 256)
    assert settings.trial_lease_seconds is None
    assert settings.idempotency_key_retention_seconds == 24 * 3600
    assert (settings.gp_cache_size, settings.torch_threads) == (64, 1)
    assert settings.api_keys is None
    assert settings.sqlite_busy_timeout_ms == 5000
    assert settings.acquisition_effort == "default"
    assert settings.is_sqlite


def test_environment_variables_feed_the_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GMMBO_PORT", "9000")
    monkeypatch.setenv("GMMBO_LOG_LEVEL", "DEBUG")
    monkeypatch.setenv("GMMBO_TRIAL_LEASE_SECONDS", "30.5")
    monkeypatch.setenv("GMMBO_DATABASE_URL", "postgresql://gmmbo:s3cret@db:5432/gmmbo")

    settings = get_settings()

    assert (settings.port, settings.log_level, settings.trial_lease_seconds) == (
        9000,
        "debug",
        30.5,
    )
    assert settings.database_url == "postgresql+psycopg://gmmbo:s3cret@db:5432/gmmbo"
    assert settings.database_url_for_logs == "postgresql+psycopg://gmmbo:***@db:5432/gmmbo"
    assert not settings.is_sqlite
    assert get_settings(port=9100).port == 9100  # overrides win over the environment


@pytest.mark.parametrize(
    "raw", [f"{GOOD_KEY}, {GOOD_KEY}x", f'["{GOOD_KEY}", "{GOOD_KEY}x"]'], ids=["csv", "json"]
)
def test_api_keys_from_the_environment(monkeypatch: pytest.MonkeyPatch, raw: str) -> None:
    monkeypatch.setenv("GMMBO_API_KEYS", raw)

    settings = Settings()

    assert settings.api_keys is not None
    assert [key.get_secret_value() for key in settings.api_keys] == [GOOD_KEY, GOOD_KEY + "x"]
    assert GOOD_KEY not in repr(settings)


def test_settings_are_read_anew_on_every_call(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GMMBO_PORT", "8001")
    first = get_settings()
    monkeypatch.setenv("GMMBO_PORT", "8002")

    assert (first.port, get_settings().port) == (8001, 8002)


@pytest.mark.parametrize(
    ("overrides", "field", "needle"),
    [
        ({"database_url": "mysql://u@h/db"}, "database_url", "unsupported database 'mysql'"),
        ({"database_url": "sqlite://"}, "database_url", "in-memory"),
        ({"max_ask_count": 65}, "max_ask_count", "at most 64"),
        ({"max_ask_count": 0}, "max_ask_count", "greater than or equal to 1"),
        ({"api_keys": ["short"]}, "api_keys", "shorter than 16 characters"),
        ({"api_keys": []}, "api_keys", "at least one key"),
        ({"port": 70000}, "port", "less than or equal to 65535"),
        ({"trial_lease_seconds": 0}, "trial_lease_seconds", "greater than 0"),
        (
            {"idempotency_key_retention_seconds": 0},
            "idempotency_key_retention_seconds",
            "greater than 0",
        ),
        ({"torch_threads": 0}, "torch_threads", "greater than or equal to 1"),
        ({"log_level": "loud"}, "log_level", "'debug'"),
        ({"sqlite_busy_timeout_ms": -1}, "sqlite_busy_timeout_ms", "greater than or equal"),
        ({"database_urll": "sqlite:///x.db"}, "database_urll", "Extra inputs"),
        ({"acquisition_effort": "quick"}, "acquisition_effort", "'default' or 'fast'"),
    ],
)
def test_invalid_settings_are_refused_naming_the_field(
    overrides: dict[str, object], field: str, needle: str
) -> None:
    with pytest.raises(ValidationError) as caught:
        Settings(**overrides)  # type: ignore[arg-type]

    (error,) = caught.value.errors()
    assert error["loc"] == (field,)
    assert needle in error["msg"]


def test_the_acquisition_effort_reaches_the_asks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``GMMBO_ACQUISITION_EFFORT`` sets the optimiser of an app given none; an override wins."""
    monkeypatch.setenv("GMMBO_ACQUISITION_EFFORT", "fast")
    url = f"sqlite:///{tmp_path / 'effort.db'}"
    cases: list[tuple[dict[str, str], AcquisitionSettings]] = [
        ({}, FAST_ACQUISITION),
        ({"acquisition_effort": "default"}, AcquisitionSettings()),
    ]
    for overrides, expected in cases:
        with live_server(service_settings(url, **overrides), acquisition=None) as server:
            assert server.app.state.operations.acquisition == expected
    assert AcquisitionSettings() != FAST_ACQUISITION


def test_production_refuses_to_run_without_api_keys() -> None:
    with pytest.raises(ValidationError, match="GMMBO_API_KEYS must be set"):
        Settings(environment="production")

    assert Settings(environment="production", api_keys=[SecretStr(GOOD_KEY)]).api_keys is not None
