"""The dashboard: ``/ui/`` serves a page that reads the public API (``/v1/...``).

No build step and no CDN: the page, its script and its stylesheet are files of this package,
and the one library, uPlot (canvas charts that draw 10,000 points in a few milliseconds), is
vendored under ``static/vendor/uplot`` with its licence. ``/`` redirects here.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["STATIC_DIR", "install_ui"]

STATIC_DIR = Path(__file__).parent / "static"


@cache
def _index_template() -> str:
    return (STATIC_DIR / "index.html").read_text(encoding="utf-8")


def install_ui(app: FastAPI) -> None:
    """Serve the dashboard at ``/ui/`` (its files at ``/ui/static``) and redirect ``/``."""
    app.mount("/ui/static", StaticFiles(directory=STATIC_DIR), name="ui-static")

    @app.get("/", include_in_schema=False)
    @app.get("/ui", include_in_schema=False)  # the page's relative links need the slash
    async def to_dashboard(request: Request) -> RedirectResponse:
        return RedirectResponse(f"{request.scope.get('root_path', '').rstrip('/')}/ui/")

    @app.get("/ui/", include_in_schema=False)
    async def dashboard(request: Request) -> HTMLResponse:
        # Tell the page whether to ask for a key first, so that it never sends a request
        # that is bound to fail (a 401 in the browser's console).
        required = request.app.state.api_keys.required
        page = _index_template().replace("{{KEYS_REQUIRED}}", "true" if required else "false")
        return HTMLResponse(page, headers={"Cache-Control": "no-cache"})
