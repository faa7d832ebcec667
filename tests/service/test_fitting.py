"""The fit worker process: same result as an inline fit, and it dies with its service.

A service killed with SIGKILL cannot shut its process pool down; its spawned fit worker must
notice and exit rather than wait for work for ever.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import torch

from gmmbo.client.schema import SpaceSpec
from gmmbo.service.bo.space import PolicySpace
from gmmbo.service.fitting import PARENT_CHECK_INTERVAL_S, FitRunner

SPACE = SpaceSpec.model_validate(
    {
        "n_components": 2,
        "n_dims": 2,
        "mean_bounds": [[0.0, 1.0], [0.0, 1.0]],
        "std_bounds": [0.05, 0.5],
    }
)

# A service stand-in: one real fit in the worker process, then the workers' pids, then wait.
_SERVICE_SCRIPT = textwrap.dedent(
    """
    import json, multiprocessing, sys, time
    import torch
    from gmmbo.client.schema import SpaceSpec
    from gmmbo.service.bo.space import PolicySpace
    from gmmbo.service.fitting import FitRunner

    space = SpaceSpec.model_validate(json.loads(sys.argv[1]))
    runner = FitRunner("process")
    dim = PolicySpace.from_spec(space).dim
    x = torch.rand(6, dim, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    y = x.sum(-1)
    runner.fit(space, "euclidean", x, y, warm_start=None, n_restarts=1, seed=0)
    print(json.dumps([p.pid for p in multiprocessing.active_children()]), flush=True)
    time.sleep(600)
    """
)


def _training_data(dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``6 x dim`` unit-cube points and their ``6`` objective values."""
    x = torch.rand(6, dim, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    return x, (x - 0.3).pow(2).sum(-1)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, exited but not yet reaped, counts as gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in status


def test_a_fit_in_the_worker_process_equals_the_same_fit_inline() -> None:
    x, y = _training_data(PolicySpace.from_spec(SPACE).dim)
    states = []
    for mode in ("process", "thread"):
        runner = FitRunner(mode)
        try:
            states.append(
                runner.fit(SPACE, "euclidean", x, y, warm_start=None, n_restarts=1, seed=3)
            )
        finally:
            runner.close()
    in_process, inline = (state.to_json() for state in states)
    assert in_process == inline


def test_the_fit_worker_exits_when_its_service_is_killed(tmp_path: Path) -> None:
    workers: list[int] = []
    with subprocess.Popen(
        [sys.executable, "-c", _SERVICE_SCRIPT, SPACE.model_dump_json()],
        stdout=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    ) as service:
        try:
            assert service.stdout is not None
            workers = json.loads(service.stdout.readline())
            assert workers, "the fit ran in no worker process"
            assert all(_alive(pid) for pid in workers)
            service.send_signal(signal.SIGKILL)
            service.wait()
            deadline = time.monotonic() + 60 * PARENT_CHECK_INTERVAL_S
            while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not any(_alive(pid) for pid in workers), "a fit worker outlived its service"
        finally:
            service.kill()
            for pid in workers:
                if _alive(pid):
                    os.kill(pid, signal.SIGKILL)
