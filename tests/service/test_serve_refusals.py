"""``gmmbo serve`` is open by default only on loopback: elsewhere it wants keys, or a flag.

Each case runs the real command in a child process; the refusals exit with status 2 before
the service opens a database or a port.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from service.cli import is_loopback

KEY = "k" * 32


def _serve(args: list[str], tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("GMMBO_")}
    return subprocess.run(
        [sys.executable, "-m", "client.cli", "serve", *args],
        env={**clean, **env},
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.7", "example.org"])
def test_a_non_loopback_address_without_keys_is_refused(host: str, tmp_path: Path) -> None:
    result = _serve(["--host", host, "--port", "0"], tmp_path)
    assert result.returncode == 2, result.stderr
    assert f"refusing to listen on {host} without API keys" in result.stderr
    assert "--allow-open" in result.stderr
    assert not (tmp_path / "gmmbo.db").exists()  # refused before touching a database


def test_production_without_keys_is_refused(tmp_path: Path) -> None:
    result = _serve(["--port", "0"], tmp_path, GMMBO_ENVIRONMENT="production")
    assert result.returncode == 2
    assert "GMMBO_API_KEYS must be set" in result.stderr
    assert not (tmp_path / "gmmbo.db").exists()


def test_short_keys_are_refused_with_a_hint(tmp_path: Path) -> None:
    result = _serve(["--host", "0.0.0.0", "--port", "0"], tmp_path, GMMBO_API_KEYS="short")
    assert result.returncode == 2
    assert "api_keys" in result.stderr and "secrets.token_urlsafe" in result.stderr


@pytest.mark.parametrize(
    ("host", "expected"),
    [
        ("127.0.0.1", True),
        ("127.8.9.10", True),
        ("::1", True),
        ("localhost", True),
        ("0.0.0.0", False),
        ("::", False),
        ("10.0.0.1", False),
        ("localhost.example.org", False),
    ],
)
def test_is_loopback(host: str, expected: bool) -> None:
    assert is_loopback(host) is expected


def test_keys_lift_the_refusal(tmp_path: Path) -> None:
    # With keys the command gets past the check; an invalid port then stops it, so no
    # server is left listening on a public address.
    result = _serve(["--host", "0.0.0.0", "--port", "70000"], tmp_path, GMMBO_API_KEYS=KEY)
    assert result.returncode == 2
    assert "refusing" not in result.stderr
    assert "port" in result.stderr
