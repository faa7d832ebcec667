"""Where GP fits run: a worker process by default, so they never slow an ask down.

The GP code here is bound by per-operation overhead in the interpreter, not by arithmetic,
so a fit on a background *thread* takes the interpreter lock from the asks it was meant to
get out of the way of (measured: asks about 2x slower while a fit runs). A fit in a worker
process runs on the second core instead. Only the data and hyperparameters cross the
process boundary: ``n x d`` floats in, a dict of lists out.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Literal

import torch

from gmmbo.client.schema import KernelName, SpaceSpec
from gmmbo.service.bo.selection import ModelState, fit_gp, model_state
from gmmbo.service.bo.space import DTYPE, PolicySpace

logger = logging.getLogger("gmmbo.fitting")


#: Seconds between a worker's checks that the service that started it is still alive.
PARENT_CHECK_INTERVAL_S = 1.0


def _init_worker(torch_threads: int, parent_pid: int) -> None:
    torch.set_num_threads(torch_threads)
    threading.Thread(
        target=_exit_with_parent, args=(parent_pid,), name="gmmbo-parent-watch", daemon=True
    ).start()


def _exit_with_parent(parent_pid: int) -> None:
    """End this worker once the service process that spawned it is gone.

    A service killed with SIGKILL cannot shut its pool down, and a spawned worker holds both
    ends of its call queue's pipe, so it never reads end-of-file: without this it would wait
    for work for ever (and keep the database file, its memory and a core's share). An orphan
    is re-parented, so its parent pid changes.
    """
    while os.getppid() == parent_pid:
        time.sleep(PARENT_CHECK_INTERVAL_S)
    os._exit(0)


def fit_hyperparameters(
    space: dict[str, Any],
    kernel: KernelName,
    train_x: list[list[float]],
    train_y: list[float],
    warm_start: dict[str, Any] | None,
    n_restarts: int,
    seed: int,
    compare: bool = True,
    train_yvar: list[float] | None = None,
) -> dict[str, Any]:
    """Fit the study's GP and return its ``ModelState`` as JSON (runs in the worker; plain
    data in and out).

    Args:
        space: the study's ``SpaceSpec`` as JSON.
        kernel: the study's kernel setting (``auto`` compares the candidates).
        train_x: ``n x d`` unit-cube vectors.
        train_y: ``n`` objective values.
        warm_start: the last ``ModelState`` as JSON.
        compare: whether an ``auto`` fit may compare the candidate kernels (see
            ``gmmbo.service.bo.selection.fit_gp``).
        train_yvar: ``n`` known noise variances (0 where unknown), or ``None``.
    """
    policy_space = PolicySpace.from_spec(SpaceSpec.model_validate(space))
    x = torch.tensor(train_x, dtype=DTYPE).reshape(-1, policy_space.dim)
    y = torch.tensor(train_y, dtype=DTYPE).unsqueeze(-1)
    warm = ModelState.from_json(warm_start, kernel) if warm_start is not None else None
    fitted = fit_gp(
        policy_space,
        kernel,
        x,
        y,
        warm_start=warm,
        n_restarts=n_restarts,
        seed=seed,
        compare=compare,
        train_yvar=None if train_yvar is None else torch.tensor(train_yvar, dtype=DTYPE)[:, None],
    )
    return model_state(fitted).to_json()


class FitRunner:
    """Runs ``fit_hyperparameters`` in a worker process (or inline, in ``thread`` mode).

    The process is started on the first fit, and started again if it dies.
    """

    def __init__(self, mode: Literal["process", "thread"], torch_threads: int = 1) -> None:
        self.mode = mode
        self.torch_threads = torch_threads
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                # spawn: a forked child would inherit torch's thread pools in a broken state.
                # Two workers: an ask that needs a fit now need not queue behind a
                # background refit of older data.
                self._pool = ProcessPoolExecutor(
                    max_workers=2,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_init_worker,
                    initargs=(self.torch_threads, os.getpid()),
                )
            return self._pool

    def fit(
        self,
        space: SpaceSpec,
        kernel: KernelName,
        train_x: torch.Tensor,
        train_y: torch.Tensor,
        *,
        warm_start: ModelState | None,
        n_restarts: int,
        seed: int,
        compare: bool = True,
        train_yvar: torch.Tensor | None = None,
    ) -> ModelState:
        """Fit and return the model state; blocks the calling thread (not the GIL)."""
        args = (
            space.model_dump(),
            kernel,
            train_x.tolist(),
            train_y.reshape(-1).tolist(),
            warm_start.to_json() if warm_start is not None else None,
            n_restarts,
            seed,
            compare,
            None if train_yvar is None else train_yvar.reshape(-1).tolist(),
        )
        state = ModelState.from_json(self._run(args), kernel)
        if state is None:  # pragma: no cover - the worker wrote this very state
            raise RuntimeError("the fit worker returned an unreadable model state")
        return state

    def _run(self, args: tuple[Any, ...]) -> dict[str, Any]:
        if self.mode == "thread":
            return fit_hyperparameters(*args)
        for attempt in range(2):
            try:
                future: Future[dict[str, Any]] = self._executor().submit(fit_hyperparameters, *args)
                return future.result()
            except BrokenProcessPool:
                logger.warning("fit worker died; starting a new one", extra={"attempt": attempt})
                with self._lock:
                    self._pool = None
        return fit_hyperparameters(*args)  # the worker keeps dying: fit here

    def close(self) -> None:
        with self._lock:
            if self._pool is not None:
                # Wait for the worker to exit (a fit in progress finishes first), so that its
                # semaphores are released and nothing outlives the service.
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None
