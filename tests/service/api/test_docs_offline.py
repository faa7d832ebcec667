"""``/docs`` works offline: Swagger UI's files come from the service, and a headless
Chromium renders every operation with no request beyond loopback.

The browser is Debian's ``chromium`` (``/usr/bin/chromium``, which ``.ci/run`` installs),
driven by Playwright for Python; Playwright's own browser downloads are never used.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

import httpx
import pytest

from gmmbo.service.api.openapi import SWAGGER_UI_ASSETS
from tests.browser import OnlyLoopback, chromium
from tests.service.api.live_server import LiveServer, live_server, service_settings


@pytest.fixture(scope="module")
def docs_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    url = f"sqlite:///{tmp_path_factory.mktemp('docs') / 'gmmbo.db'}"
    with live_server(service_settings(url)) as server:
        yield server


def test_the_docs_page_loads_its_files_from_the_service(docs_server: LiveServer) -> None:
    with docs_server.client() as client:
        page = client.get("/docs")
        assert page.status_code == 200
        sources = re.findall(r'(?:src|href)="([^"]+)"', page.text)
        assert sources, page.text
        assert all(source.startswith(SWAGGER_UI_ASSETS) for source in sources), sources
        assert "validatorUrl" in page.text  # the online validator badge is off
        for source in sources:
            asset = client.get(source)
            assert asset.status_code == 200, source
            assert len(asset.content) > 100, source
        assert client.get("/redoc").status_code == 404  # ReDoc's page would need a CDN


def test_swagger_ui_renders_every_operation_with_no_network(docs_server: LiveServer) -> None:
    with httpx.Client(base_url=docs_server.url) as client:
        document = client.get("/openapi.json").json()
    operations = {
        (method.upper(), path)
        for path, methods in document["paths"].items()
        for method in methods
        if method in {"get", "post", "delete", "put", "patch"}
    }
    only_loopback = OnlyLoopback()
    with chromium() as browser:
        page = browser.new_page()
        page.route("**/*", only_loopback)
        page.goto(f"{docs_server.url}/docs")
        page.wait_for_selector(".opblock-summary", timeout=60_000)
        shown = set()
        for block in page.query_selector_all(".opblock-summary"):
            method = block.query_selector(".opblock-summary-method")
            path = block.query_selector(".opblock-summary-path")
            assert method is not None and path is not None
            shown.add((method.inner_text().strip(), path.inner_text().strip()))
        title = page.inner_text(".info .title")
    assert only_loopback.outside == []
    assert shown == operations
    assert "gmmbo" in title
