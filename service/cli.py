"""``gmmbo serve``: run the service with uvicorn."""

from __future__ import annotations

import argparse
import ipaddress
import os
import signal
import sys
import threading
import time

from pydantic import ValidationError

from gmmbo.commands.cli import missing_extra

DESCRIPTION = """\
Run the gmmbo service: the HTTP ask/tell API, with one GP per study, persisted in SQLite
(default: ./gmmbo.db) or PostgreSQL. Every option can also be set by an environment
variable GMMBO_<OPTION> (e.g. GMMBO_DATABASE_URL); a flag wins over the variable.
"""

EPILOG = """\
examples:
  gmmbo serve                                  # 127.0.0.1:8000, ./gmmbo.db
  gmmbo serve --port 9000 --database-url sqlite:////tmp/studies.db
  GMMBO_API_KEYS=$(python -c 'import secrets; print(secrets.token_urlsafe(32))') \\
    gmmbo serve --host 0.0.0.0 --database-url postgresql://gmmbo@db/gmmbo
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", help="interface to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000; 0 picks a free one)")
    parser.add_argument(
        "--database-url",
        help="sqlite:///path/to/file.db (default sqlite:///./gmmbo.db) or postgresql://...",
    )
    parser.add_argument("--log-level", help="debug, info (default), warning, error")
    parser.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="shut down (as on SIGTERM) when the process that started this one exits: for "
        "launchers such as the SDK's LocalService, so that a killed benchmark or test run "
        "leaves no server behind",
    )
    parser.add_argument(
        "--allow-open",
        action="store_true",
        help="listen on a non-loopback address without API keys (anyone who can reach it "
        "can read and change every study)",
    )


def watch_parent(parent_pid: int, interval: float = 1.0) -> threading.Thread:
    """Send this process SIGTERM (uvicorn's graceful shutdown) once its parent is gone: an
    orphan is re-parented, so its parent pid changes. A daemon thread, started here."""

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(interval)
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=watch, name="gmmbo-parent-watch", daemon=True)
    thread.start()
    return thread


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args: argparse.Namespace) -> int:
    try:
        import uvicorn

        from gmmbo.service.errors import GmmboError
        from gmmbo.service.settings import Settings
        from gmmbo.service.storage import SQLStorage
    except ImportError as exc:  # a client-only install: the service package without its extra
        print(f"gmmbo serve: {missing_extra('service', exc)}", file=sys.stderr)
        return 2

    overrides = {
        key: value
        for key, value in {
            "host": args.host,
            "port": args.port,
            "database_url": args.database_url,
            "log_level": args.log_level,
        }.items()
        if value is not None
    }
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        for error in exc.errors():
            field = ".".join(str(p) for p in error["loc"]) or "settings"
            message = str(error["msg"]).removeprefix("Value error, ")
            print(f"gmmbo serve: {field}: {message}", file=sys.stderr)
        return 2
    if settings.api_keys is None and not is_loopback(settings.host) and not args.allow_open:
        print(
            f"gmmbo serve: refusing to listen on {settings.host} without API keys: set "
            "GMMBO_API_KEYS, or pass --allow-open if the network is trusted",
            file=sys.stderr,
        )
        return 2
    try:  # one line that says what is wrong, before uvicorn would print a traceback
        with SQLStorage.from_settings(settings) as storage:
            storage.upgrade_schema()
    except GmmboError as exc:
        print(f"gmmbo serve: {settings.database_url_for_logs}: {exc}", file=sys.stderr)
        return 1
    try:  # torch and BoTorch take seconds to import: only once the checks above have passed
        from gmmbo.service.app import create_app
    except ImportError as exc:
        print(f"gmmbo serve: {missing_extra('service', exc)}", file=sys.stderr)
        return 2
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=30,
        access_log=False,
    )
    server = uvicorn.Server(config)
    if args.exit_with_parent:
        watch_parent(os.getppid())
    if settings.port:  # port 0: the system picks one, uvicorn's own log line names it
        shown = "localhost" if settings.host in ("0.0.0.0", "::") else settings.host
        shown = f"[{shown}]" if ":" in shown else shown
        print(
            f"gmmbo serve: dashboard at http://{shown}:{settings.port}/ui/, "
            f"API docs at http://{shown}:{settings.port}/docs",
            file=sys.stderr,
            flush=True,
        )
    try:
        server.run()
    except KeyboardInterrupt:
        # Ctrl-C: uvicorn has shut down cleanly and re-raised the signal; nothing to show.
        return 130
    return 0
