"""Dashboard: how fast a study's page loads with 10,000 trials, and the pictures of each page.

    python -m benchmarks.dashboard --out DIR                       # 10,000 trials, 5 loads
    python -m benchmarks.dashboard --out DIR --screenshots docs/img
    python -m benchmarks.dashboard --out DIR --quick               # 300 trials, 1 load (tests)

A real ``gmmbo serve`` (``LocalService``) on a SQLite file serves two studies of the
simulator's default task (``T0-f2``, its GMR execution declared):

* ``reach-f2``, a real run: ``Study.optimize`` with the service's defaults (``kernel: auto``)
  for ``--run-trials`` rollouts, and one trial left pending (a worker evaluating it);
* ``reach-f2-10k``: ``--trials`` random policies of the space (the simulator's
  ``sample_policy``) rolled out and attached through the storage (``attach_trial``, the
  path ``POST /trials`` takes) before the service starts, so that the page has that many
  real trials to draw.

Measured: the API calls the study page makes (``/progress``, ``/history``, one
``/trial-page`` of 50), each ``--loads`` times over HTTP, and the page load in headless
Chromium (Debian's, via Playwright): from navigation to the moment the page shows its curve
and table (``window.gmmboStudyShownAt``, ``performance.now()`` at the first render), for a
fresh page each time; the same for the studies list and a trial's page. Medians are
reported; so is the machine's load (``benchmarks.machine_info``).

Writes ``DIR/dashboard.json`` and ``DIR/dashboard.md``; with ``--screenshots DIR2`` also
``dashboard_studies.png``, ``dashboard_study.png``, ``dashboard_trial.png`` and
``dashboard_10k.png`` in DIR2.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, get_args

import httpx
import numpy as np
from playwright.sync_api import Page, sync_playwright

from benchmarks.machine_info import describe, git_revision
from benchmarks.results import write_json, write_text
from gmmbo.client import Client, Study
from gmmbo.client.schema import KernelName, StudyCreate
from gmmbo.commands.local_service import LocalService
from gmmbo.service.storage import SQLStorage
from gmmbo.simulator.suite import SuiteTask, suite_task

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu"]
DEFAULT_OUT = Path("benchmarks/out/dashboard")
PAGE_TIMEOUT_MS = 120_000


def _progress(message: str) -> None:
    print(f"[dashboard] {message}", file=sys.stderr, flush=True)


def fill_study(database_url: str, task: SuiteTask, n_trials: int, seed: int = 0) -> str:
    """Create ``reach-f2-10k`` and attach ``n_trials`` rolled-out random policies."""
    rng = np.random.default_rng(seed)
    spec = StudyCreate.model_validate(
        {
            "name": f"{task.name}-{n_trials}",
            "space": task.space().model_dump(),
            "objective": {"metric": task.metric, "goal": task.goal},
            "seed": seed,
        }
    )
    with SQLStorage(database_url) as storage:
        storage.upgrade_schema()
        study = storage.create_study(spec)
        started = time.monotonic()
        for i in range(n_trials):
            policy = task.sample_policy(rng)
            storage.attach_trial(study.id, policy.model_dump(), task.evaluate(policy, seed=i))
            if (i + 1) % 1000 == 0 or i + 1 == n_trials:
                rate = (i + 1) / (time.monotonic() - started)
                _progress(f"attached {i + 1}/{n_trials} trials ({rate:.0f}/s)")
    return study.id


def run_study(client: Client, task: SuiteTask, n_trials: int, kernel: KernelName) -> Study:
    """A real run of the default settings (but ``kernel``), with one trial left pending."""
    study = Study.create(
        client, "reach-f2", task.space(), metric=task.metric, goal=task.goal, kernel=kernel
    )
    study.optimize(
        lambda policy: task.evaluate(policy),
        n_trials,
        progress=lambda p: _progress(f"reach-f2: {p.n_done}/{n_trials} rollouts"),
    )
    study.ask(worker_id="arm-2")
    return study


def api_timings(url: str, study_id: str, repeats: int) -> dict[str, float]:
    """Median seconds of each API call the study page makes."""
    paths = {
        "progress": f"/v1/studies/{study_id}/progress",
        "history": f"/v1/studies/{study_id}/history",
        "trial_page": f"/v1/studies/{study_id}/trial-page?limit=50",
        "studies": "/v1/progress",
    }
    medians: dict[str, float] = {}
    with httpx.Client(base_url=url, timeout=120) as client:
        for name, path in paths.items():
            seconds = []
            for _ in range(repeats):
                started = time.perf_counter()
                response = client.get(path)
                seconds.append(time.perf_counter() - started)
                response.raise_for_status()
            medians[name] = statistics.median(seconds)
            medians[f"{name}_bytes"] = len(response.content)
    return medians


def _shown_at(page: Page, marker: str) -> float:
    page.wait_for_function(f"window.{marker} !== undefined", timeout=PAGE_TIMEOUT_MS)
    return float(page.evaluate(f"window.{marker}")) / 1000.0


def page_loads(browser: Any, url: str, marker: str, repeats: int) -> list[float]:
    """Seconds from navigation to the page's first full render, on fresh pages."""
    seconds = []
    for _ in range(repeats):
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(url)
        seconds.append(_shown_at(page, marker))
        page.close()
    return seconds


def screenshot(browser: Any, url: str, marker: str, path: Path, full_page: bool) -> None:
    page = browser.new_page(viewport={"width": 1280, "height": 900}, device_scale_factor=1)
    page.goto(url)
    _shown_at(page, marker)
    model = page.locator("#model")
    if model.count() and model.inner_text().startswith("Loading"):  # GET /model's relevance
        page.wait_for_selector("#relevance .bar", timeout=PAGE_TIMEOUT_MS)
    page.screenshot(path=str(path), full_page=full_page)
    page.close()
    _progress(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.dashboard",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--trials", type=int, default=10_000, help="trials of the big study")
    parser.add_argument("--run-trials", type=int, default=30, help="rollouts of the real run")
    parser.add_argument(
        "--kernel", default="auto", choices=get_args(KernelName), help="the real run's kernel"
    )
    parser.add_argument("--loads", type=int, default=5, help="page loads measured per page")
    parser.add_argument("--screenshots", type=Path, default=None, help="directory for PNGs")
    parser.add_argument("--quick", action="store_true", help="300 trials, 1 load (tests)")
    args = parser.parse_args(argv)
    if args.quick:  # explicit --trials / --run-trials still win
        args.loads = 1
        args.trials = 300 if args.trials == parser.get_default("trials") else args.trials
        if args.run_trials == parser.get_default("run_trials"):
            args.run_trials = 10
    if args.trials < 1 or args.run_trials < 1 or args.loads < 1:
        parser.error("--trials, --run-trials and --loads: at least 1")
    machine = describe()
    task = suite_task("T0-f2")
    with tempfile.TemporaryDirectory(prefix="gmmbo-dashboard-") as tmp:
        directory = Path(tmp)
        database_url = f"sqlite:///{directory / 'gmmbo.db'}"
        _progress(f"rolling out and attaching {args.trials} trials")
        big = fill_study(database_url, task, args.trials)
        with (
            LocalService(directory=directory, database_url=database_url) as service,
            Client(service.url) as client,
        ):
            study = run_study(client, task, args.run_trials, args.kernel)
            best = study.best_trial
            assert best is not None
            api = api_timings(service.url, big, max(3, args.loads))
            started = time.perf_counter()
            client.model(study.id)
            api["model_of_the_run"] = time.perf_counter() - started
            ui = f"{service.url}/ui/"
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                loads = {
                    "studies": page_loads(browser, ui, "gmmboStudiesShownAt", args.loads),
                    "study_10k": page_loads(
                        browser, f"{ui}#/study/{big}", "gmmboStudyShownAt", args.loads
                    ),
                    "study_run": page_loads(
                        browser, f"{ui}#/study/{study.id}", "gmmboStudyShownAt", args.loads
                    ),
                    "trial": page_loads(
                        browser,
                        f"{ui}#/study/{study.id}/trial/{best.id}",
                        "gmmboTrialShownAt",
                        args.loads,
                    ),
                }
                if args.screenshots is not None:
                    args.screenshots.mkdir(parents=True, exist_ok=True)
                    for name, url, marker, full in [
                        ("studies", ui, "gmmboStudiesShownAt", False),
                        ("study", f"{ui}#/study/{study.id}", "gmmboStudyShownAt", True),
                        (
                            "trial",
                            f"{ui}#/study/{study.id}/trial/{best.id}",
                            "gmmboTrialShownAt",
                            False,
                        ),
                        ("10k", f"{ui}#/study/{big}", "gmmboStudyShownAt", False),
                    ]:
                        screenshot(
                            browser, url, marker, args.screenshots / f"dashboard_{name}.png", full
                        )
                browser.close()
    medians = {k: statistics.median(v) for k, v in loads.items()}
    report: dict[str, Any] = {
        "command": " ".join(["python -m benchmarks.dashboard", *(argv or sys.argv[1:])]),
        "revision": git_revision(),
        "machine": machine | {"load_average_at_end": describe()["load_average_at_start"]},
        "settings": {
            "trials": args.trials,
            "run_trials": args.run_trials,
            "kernel": args.kernel,
            "loads": args.loads,
        },
        "api_seconds": api,
        "page_load_seconds": loads,
        "page_load_median_seconds": medians,
    }
    write_json(args.out / "dashboard.json", report)
    lines = [
        f"# Dashboard: page loads with {args.trials:,} trials",
        "",
        f"Machine: {machine['cpu_model']}, {machine['cores']} cores, load "
        f"{machine['load_average_at_start']} at start. Revision {git_revision()}.",
        "",
        "| page | median load (s) | loads |",
        "|---|---|---|",
        *(f"| {k} | {medians[k]:.3f} | {len(loads[k])} |" for k in loads),
        "",
        f"API calls on the {args.trials:,}-trial study (median s): "
        + ", ".join(f"{k} {api[k]:.3f}" for k in ("progress", "history", "trial_page", "studies"))
        + f"; /history is {api['history_bytes'] / 1e3:.0f} kB. GET /model of the "
        f"{args.run_trials}-trial run (relevance included): {api['model_of_the_run']:.2f} s.",
        "",
    ]
    text = "\n".join(lines)
    write_text(args.out / "dashboard.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
