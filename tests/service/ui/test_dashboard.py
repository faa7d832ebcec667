"""The dashboard in a real browser (Debian's Chromium via Playwright) against a real
``gmmbo serve`` with real studies: pages load with no console errors and no request off the
machine, the curve has one point per completed trial, the table pages and sorts, a study's
page follows a tell without a reload, and one API key's UI cannot see another key's study.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import ConsoleMessage, Page

from gmmbo.commands.local_service import LocalService
from tests.browser import OnlyLoopback, chromium
from tests.service.api.bodies import policy_body, study_body

ROOT = Path(__file__).resolve().parents[3]
N_ATTACHED = 130
KEY_A = "dashboard-key-a-0123456789"
KEY_B = "dashboard-key-b-9876543210"
TIMEOUT_MS = 60_000


def _attach(client: httpx.Client, study_id: str, shift: float, cost: float) -> None:
    response = client.post(
        f"/v1/studies/{study_id}/trials",
        json={"policy": policy_body(shift), "values": {"cost": cost, "f1": 2 * cost}},
    )
    assert response.status_code == 201, response.text


def _create(client: httpx.Client, name: str, **overrides: Any) -> str:
    response = client.post("/v1/studies", json=study_body(name, **overrides))
    assert response.status_code == 201, response.text
    study_id: str = response.json()["id"]
    return study_id


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalService]:
    with LocalService(directory=tmp_path_factory.mktemp("dashboard")) as running:
        yield running


@pytest.fixture(scope="module")
def studies(service: LocalService) -> dict[str, str]:
    """``small``: 8 attached trials, one failed and one pending ask (euclidean kernel, so
    that its model is quick to fit); ``large``: ``N_ATTACHED`` attached trials."""
    with httpx.Client(base_url=service.url, timeout=120) as client:
        small = _create(client, "small", kernel="euclidean", n_initial=50)
        for i in range(8):
            _attach(client, small, i / 8, (i - 3.3) ** 2 / 10)
        asked = client.post(f"/v1/studies/{small}/ask", json={"count": 2, "worker_id": "arm-7"})
        assert asked.status_code == 200, asked.text
        failed = asked.json()["trials"][0]["id"]
        told = client.post(
            f"/v1/studies/{small}/tell", json={"trial_id": failed, "status": "failed"}
        )
        assert told.status_code == 200, told.text
        large = _create(client, "large", n_initial=500)
        for i in range(N_ATTACHED):
            _attach(client, large, (i % 17) / 17, ((i * 7919) % 1000) / 1000 + 0.001)
    return {"small": small, "large": large}


class Console:
    """A page's console errors and warnings, and its uncaught exceptions."""

    def __init__(self, page: Page) -> None:
        self.problems: list[str] = []
        page.on("console", self._message)
        page.on("pageerror", lambda error: self.problems.append(f"pageerror: {error}"))

    def _message(self, message: ConsoleMessage) -> None:
        if message.type in ("error", "warning"):
            self.problems.append(f"{message.type}: {message.text}")


def _points(page: Page) -> int:
    return int(page.get_attribute("#chart", "data-points") or 0)


def _wait_for_points(page: Page, n: int) -> None:
    page.wait_for_function(
        f"document.querySelector('#chart')?.dataset.points === '{n}'", timeout=TIMEOUT_MS
    )


def test_every_page_loads_with_no_console_error_and_no_outside_request(
    service: LocalService, studies: dict[str, str]
) -> None:
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        console = Console(page)
        only_loopback = OnlyLoopback()
        page.route("**/*", only_loopback)

        page.goto(f"{service.url}/")  # redirects to /ui/
        page.wait_for_selector(f"tr[data-study='{studies['small']}']", timeout=TIMEOUT_MS)
        names = page.locator("#studies tbody td:first-child").all_inner_texts()
        assert names == ["small", "large"]
        page.fill("#filter", "lar")
        assert page.locator("#studies tbody td:first-child").all_inner_texts() == ["large"]
        page.fill("#filter", "")

        page.click(f"tr[data-study='{studies['small']}']")
        _wait_for_points(page, 8)
        page.wait_for_selector("#relevance .bar", timeout=TIMEOUT_MS)
        assert page.locator("#relevance .bar").count() == 3  # one bar per component
        assert page.inner_text("#model-kernel") == "euclidean"
        # The small study has a trial told failed: its model panel names the failure model.
        assert "1 failed and 8 completed" in page.inner_text("#failure-model")
        with httpx.Client(base_url=service.url) as client:
            model = client.get(f"/v1/studies/{studies['small']}/model").json()
        page.click("#model summary")
        assert page.inner_text("#lengthscales").count(":") == len(model["lengthscales"])
        pending = page.locator("#pending tbody tr")
        assert pending.count() == 1 and "arm-7" in pending.inner_text()
        assert "failed" in page.inner_text("#trials tbody")

        page.click("#trials tbody tr:first-child")
        page.wait_for_selector("svg.policy", timeout=TIMEOUT_MS)
        assert page.get_attribute("svg.policy", "data-components") == "3"
        assert page.locator("svg.policy ellipse").count() == 3
        assert page.locator("#reference").count() == 1  # the space declares GMR
        page.select_option("#dim-a", "1")
        page.select_option("#dim-b", "0")
        assert page.locator("svg.policy ellipse").count() == 3
    assert only_loopback.outside == []
    assert console.problems == []


def test_the_curve_has_a_point_per_completed_trial_and_the_table_pages(
    service: LocalService, studies: dict[str, str]
) -> None:
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        console = Console(page)
        page.goto(f"{service.url}/ui/#/study/{studies['large']}")
        _wait_for_points(page, N_ATTACHED)
        assert page.get_attribute("#chart", "data-trials") == str(N_ATTACHED)
        # The table is its own request: the chart may be drawn before its first page is in.
        page.wait_for_function(
            "document.querySelector('#range').textContent.length > 0", timeout=TIMEOUT_MS
        )
        assert page.inner_text("#range") == f"1–50 of {N_ATTACHED}"
        numbers = page.locator("#trials tbody td:first-child").all_inner_texts()
        assert numbers == [str(i) for i in range(50)]

        page.click("#next")
        page.wait_for_function("document.querySelector('#range').textContent.startsWith('51')")
        assert page.inner_text("#range") == f"51–100 of {N_ATTACHED}"
        assert page.locator("#trials tbody td:first-child").first.inner_text() == "50"
        page.click("#next")
        page.wait_for_function("document.querySelector('#range').textContent.startsWith('101')")
        assert page.inner_text("#range") == f"101–{N_ATTACHED} of {N_ATTACHED}"
        assert page.is_disabled("#next") and not page.is_disabled("#prev")

        page.click("#trials th[data-key='value']")  # ascending by cost, from the first page
        page.wait_for_function("document.querySelector('#range').textContent.startsWith('1–')")
        with httpx.Client(base_url=service.url) as client:
            history = client.get(f"/v1/studies/{studies['large']}/history").json()
        cheapest = min(range(N_ATTACHED), key=lambda i: (history["value"][i], i))
        first = page.locator("#trials tbody td:first-child").first
        assert first.inner_text() == str(cheapest)
    assert console.problems == []


def test_a_study_page_follows_asks_and_tells_without_a_reload(
    service: LocalService, studies: dict[str, str]
) -> None:
    with httpx.Client(base_url=service.url, timeout=120) as client:
        study_id = _create(client, "live", n_initial=50)
        _attach(client, study_id, 0.1, 0.5)
        with chromium() as browser:
            page = browser.new_page()
            console = Console(page)
            page.goto(f"{service.url}/ui/#/study/{study_id}")
            _wait_for_points(page, 1)
            page.evaluate("window.__sameDocument = true")
            asked = client.post(f"/v1/studies/{study_id}/ask", json={"worker_id": "arm-2"})
            assert asked.status_code == 200, asked.text
            trial = asked.json()["trials"][0]
            page.wait_for_selector("#pending tbody tr", timeout=TIMEOUT_MS)
            assert "arm-2" in page.inner_text("#pending tbody")
            told = client.post(
                f"/v1/studies/{study_id}/tell",
                json={"trial_id": trial["id"], "values": {"cost": 0.125}},
            )
            assert told.status_code == 200, told.text
            _wait_for_points(page, 2)
            page.wait_for_function(
                "!document.querySelector('#pending tbody tr')", timeout=TIMEOUT_MS
            )
            assert "0.125" in page.inner_text("#stats")  # the new best
            assert page.evaluate("window.__sameDocument") is True
        assert console.problems == []


def test_with_keys_one_keys_ui_cannot_see_anothers_study(tmp_path: Path) -> None:
    env = {"GMMBO_API_KEYS": f"{KEY_A},{KEY_B}"}
    with LocalService(directory=tmp_path, env=env) as keyed:
        with (
            httpx.Client(base_url=keyed.url, headers={"X-API-Key": KEY_A}) as alice,
            httpx.Client(base_url=keyed.url, headers={"X-API-Key": KEY_B}) as bob,
        ):
            alices = _create(alice, "alice-study")
            bobs = _create(bob, "bob-study")
        with chromium() as browser:
            page = browser.new_page()
            console = Console(page)
            page.goto(f"{keyed.url}/ui/")
            page.wait_for_selector("form.key-form", timeout=TIMEOUT_MS)
            page.fill("form.key-form input[name=key]", KEY_A)
            page.click("form.key-form button")
            page.wait_for_selector(f"tr[data-study='{alices}']", timeout=TIMEOUT_MS)
            assert page.locator(f"tr[data-study='{bobs}']").count() == 0
            assert page.locator("#studies tbody tr").count() == 1
            assert page.evaluate("sessionStorage.getItem('gmmbo-api-key')") == KEY_A
            assert KEY_A not in page.url

            page.goto(f"{keyed.url}/ui/#/study/{bobs}")
            page.wait_for_selector("main .error", timeout=TIMEOUT_MS)
            assert f"no study with id '{bobs}'" in page.inner_text("main .error")
            assert "bob-study" not in page.content()
        # Bob's study is a 404 for Alice, which the browser logs as a failed resource load.
        assert all("404" in problem for problem in console.problems), console.problems
        log = (tmp_path / "service.log").read_text()
        assert KEY_A not in log and KEY_B not in log


def test_a_demo_on_a_running_service_says_where_to_watch_it_live(
    service: LocalService, tmp_path: Path
) -> None:
    demo = subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", "demo", "--budget", "3",
         "--server", service.url, "--out", str(tmp_path / "demo")],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    assert demo.returncode == 0, demo.stderr
    printed = re.search(r"watch it live: (\S+)/ui/#/study/([0-9a-f]{32})$", demo.stderr, re.M)
    assert printed is not None, demo.stderr
    assert printed.group(1) == service.url
    with httpx.Client(base_url=service.url) as client:  # the study stays on the service
        progress = client.get(f"/v1/studies/{printed.group(2)}/progress").json()
    assert progress["n_completed"] == 3
    with chromium() as browser:
        page = browser.new_page()
        page.goto(printed.group(0).removeprefix("watch it live: "))
        _wait_for_points(page, 3)


def test_a_multi_objective_study_shows_its_pareto_front(service: LocalService) -> None:
    """Two objectives (cost down, f1 up) and a constraint on effort: the study page draws every
    completed trial on the objectives' plane and marks the service's Pareto front (the
    non-dominated feasible trials, ``/pareto``), with no console error."""
    values = [
        (0.9, 0.1), (0.5, 0.4), (0.2, 0.2), (0.7, 0.9), (0.3, 0.6), (0.1, 0.05),
        (0.6, 0.3), (0.4, 0.8), (0.8, 0.95), (0.25, 0.1), (0.35, 0.5), (0.15, 0.3),
    ]  # fmt: skip
    body = study_body("pareto", n_initial=100)
    del body["objective"]
    body["objectives"] = [
        {"metric": "cost", "goal": "minimize"},
        {"metric": "f1", "goal": "maximize"},
    ]
    body["constraints"] = [{"metric": "effort", "op": "<=", "bound": 0.9}]
    with httpx.Client(base_url=service.url, timeout=120) as client:
        created = client.post("/v1/studies", json=body)
        assert created.status_code == 201, created.text
        study_id = created.json()["id"]
        for i, (cost, f1) in enumerate(values):
            response = client.post(
                f"/v1/studies/{study_id}/trials",
                json={
                    "policy": policy_body(i / 12),
                    # The cheapest trial breaks the constraint: it is not on the front.
                    "values": {"cost": cost, "f1": f1, "effort": 1.0 if cost == 0.1 else 0.5},
                },
            )
            assert response.status_code == 201, response.text
        front = client.get(f"/v1/studies/{study_id}/pareto").json()["trials"]
    # Of the 11 feasible trials, 5 are non-dominated: (0.15, 0.3), (0.3, 0.6), (0.4, 0.8),
    # (0.7, 0.9) and (0.8, 0.95).
    assert len(front) == 5
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        console = Console(page)
        page.goto(f"{service.url}/ui/#/study/{study_id}")
        page.wait_for_function(
            f"document.querySelector('#pareto')?.dataset.points === '{len(values)}'",
            timeout=TIMEOUT_MS,
        )
        assert page.get_attribute("#pareto", "data-front") == str(len(front))
        assert "Pareto front" in page.inner_text("main")
        # Each modelled metric has its own GP: the model panel shows the one chosen.
        options = page.locator("#model-metric option").all_inner_texts()
        assert options == ["cost", "f1", "effort"]
        page.wait_for_selector("#model[data-metric='cost'] #relevance .bar", timeout=TIMEOUT_MS)
        page.select_option("#model-metric", "f1")
        page.wait_for_selector("#model[data-metric='f1'] #relevance .bar", timeout=TIMEOUT_MS)
        with httpx.Client(base_url=service.url, timeout=120) as client:
            of_f1 = client.get(f"/v1/studies/{study_id}/model", params={"metric": "f1"}).json()
        assert page.inner_text("#model-kernel") == of_f1["kernel"]
        shown = page.locator("#relevance .bar .num").all_inner_texts()
        assert shown == [f"{100 * share:.1f} %" for share in of_f1["component_relevance"]]
    assert console.problems == []
