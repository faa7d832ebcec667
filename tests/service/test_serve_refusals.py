"""``gmmbo serve`` is open by default only on loopback: elsewhere it wants keys, or a flag;
a database it cannot use is one line that names the fix; Ctrl-C stops it without a traceback.

Each case runs the real command in a child process; the refusals exit with status 2 before
the service opens a database or a port.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from sqlalchemy.engine import URL

from gmmbo.commands.local_service import free_port
from gmmbo.commands.wait import wait_until_ready
from gmmbo.service.cli import is_loopback

KEY = "k" * 32


def _serve(args: list[str], tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("GMMBO_")}
    return subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", "serve", *args],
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


# ------------------------------------------------- one line where a traceback would be


@pytest.mark.postgres
def test_a_postgresql_database_that_does_not_exist_is_one_line_naming_createdb(
    postgres_server_url: URL, tmp_path: Path
) -> None:
    name = f"gmmbo_missing_{uuid.uuid4().hex[:8]}"
    url = postgres_server_url.set(database=name).render_as_string(hide_password=False)
    result = _serve(["--port", "0", "--database-url", url], tmp_path)
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1, result.stderr  # one line, no traceback
    assert f'database "{name}" does not exist' in result.stderr
    assert f"createdb -h {postgres_server_url.host}" in result.stderr
    assert f'CREATE DATABASE "{name}"' in result.stderr
    assert "retry later" not in result.stderr


def test_a_sqlite_file_in_a_missing_directory_is_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "no" / "such" / "dir"
    result = _serve(["--port", "0", "--database-url", f"sqlite:///{missing}/x.db"], tmp_path)
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1, result.stderr
    assert f"mkdir -p {missing}" in result.stderr


def test_ctrl_c_stops_the_service_cleanly_without_a_traceback(tmp_path: Path) -> None:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("GMMBO_")}
    port = free_port()
    log = tmp_path / "serve.log"
    with log.open("wb") as output:
        process = subprocess.Popen(
            [sys.executable, "-m", "gmmbo.commands.cli", "serve", "--port", str(port)],
            env=clean,
            cwd=tmp_path,
            stdout=output,
            stderr=subprocess.STDOUT,
            # As in a terminal: SIGINT raises KeyboardInterrupt (a background job of a
            # non-interactive shell would have it ignored).
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
        try:
            assert wait_until_ready(f"http://127.0.0.1:{port}", 120, process.pid) is None
            process.send_signal(signal.SIGINT)
            status = process.wait(timeout=60)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    text = log.read_text()
    assert status == 130, text
    assert "Application shutdown complete" in text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text
