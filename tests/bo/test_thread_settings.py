"""GPyTorch's, linear_operator's and BoTorch's settings are per thread once the BO layer is
imported (``gmmbo.service.bo.thread_settings``)."""

from __future__ import annotations

import ast
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import botorch
import botorch.settings
import gpytorch
import gpytorch.settings
import linear_operator
import linear_operator.settings
import torch

import gmmbo.service.bo  # noqa: F401  (installs the per-thread settings)
from gmmbo.service.bo.thread_settings import STORED, PerThread, setting_classes

#: Where the libraries assign a stored attribute directly: the setters ``install`` replaces,
#: and botorch's import-time defaults (read as the defaults, since they run before it).
ALLOWED_WRITES = {
    ("gpytorch/settings.py", "_set_value"),
    ("gpytorch/settings.py", "_set_state"),
    ("gpytorch/settings.py", "_set_num_probe_vectors"),
    ("linear_operator/settings.py", "_set_value"),
    ("linear_operator/settings.py", "_set_state"),
    ("botorch/settings.py", "_set_state"),
    ("botorch/__init__.py", None),
}


def direct_writes(package: Any) -> set[tuple[str, str | None]]:
    """(file, enclosing function) of every ``x.<stored attribute> = ...`` in ``package``."""
    root = Path(package.__file__).parent
    found: set[tuple[str, str | None]] = set()

    def visit(node: ast.AST, function: str | None, path: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = function
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                name = child.name
            targets: list[ast.expr] = []
            if isinstance(child, ast.Assign):
                targets = list(child.targets)
            elif isinstance(child, ast.AugAssign | ast.AnnAssign):
                targets = [child.target]
            for target in targets:
                if isinstance(target, ast.Attribute) and target.attr in STORED:
                    found.add((path, function))
            visit(child, name, path)

    for file in root.rglob("*.py"):
        path = f"{root.name}/{file.relative_to(root).as_posix()}"
        visit(ast.parse(file.read_text(encoding="utf-8")), None, path)
    return found


def test_the_libraries_write_their_settings_only_through_the_replaced_setters() -> None:
    writes = set().union(*(direct_writes(p) for p in (gpytorch, linear_operator, botorch)))
    assert writes <= ALLOWED_WRITES, sorted(writes - ALLOWED_WRITES, key=str)


def test_every_setting_class_stores_its_values_per_thread() -> None:
    classes = setting_classes()
    assert gpytorch.settings.fast_pred_var in classes
    assert botorch.settings.propagate_grads in classes
    plain = [
        f"{cls.__module__}.{cls.__qualname__}.{name}"
        for cls in classes
        for name in STORED
        if name in cls.__dict__ and not isinstance(cls.__dict__[name], PerThread)
    ]
    assert plain == []


def read() -> tuple[object, ...]:
    return (
        gpytorch.settings.lazily_evaluate_kernels.on(),
        gpytorch.settings.fast_pred_var.on(),
        gpytorch.settings.fast_pred_var.num_probe_vectors(),
        linear_operator.settings.cholesky_jitter.value(torch.double),
        gpytorch.settings.max_eager_kernel_size.value(),
        botorch.settings.propagate_grads.on(),
    )


def in_thread(function: Callable[[], object]) -> object:
    out: list[object] = []
    thread = threading.Thread(target=lambda: out.append(function()))
    thread.start()
    thread.join()
    return out[0]


def test_a_context_entered_on_one_thread_is_invisible_to_another() -> None:
    defaults = read()
    inside = threading.Event()
    release = threading.Event()
    seen: dict[str, tuple[object, ...]] = {}

    def enter() -> None:
        with (
            gpytorch.settings.lazily_evaluate_kernels(not defaults[0]),
            gpytorch.settings.fast_pred_var(not defaults[1], num_probe_vectors=3),
            linear_operator.settings.cholesky_jitter(double_value=1e-3),
            gpytorch.settings.max_eager_kernel_size(7),
            botorch.settings.propagate_grads(not defaults[5]),
        ):
            seen["inside"] = read()
            inside.set()
            release.wait(timeout=30)
        seen["after"] = read()

    thread = threading.Thread(target=enter)
    thread.start()
    assert inside.wait(timeout=30)
    seen["other thread meanwhile"] = in_thread(read)  # type: ignore[assignment]
    seen["main meanwhile"] = read()
    release.set()
    thread.join()
    assert seen["inside"] == (not defaults[0], not defaults[1], 3, 1e-3, 7, not defaults[5])
    assert seen["other thread meanwhile"] == defaults
    assert seen["main meanwhile"] == defaults
    assert seen["after"] == defaults


def test_a_thread_leaving_out_of_order_leaves_no_stale_value_behind() -> None:
    """Process-wide, A enters (saves True, sets False), B enters (saves False), A leaves
    (restores True), B leaves (restores False): the flag stayed False for everyone."""
    flag = gpytorch.settings.lazily_evaluate_kernels
    default = flag.on()
    a_in, b_in, a_out = threading.Event(), threading.Event(), threading.Event()

    def a() -> None:
        with flag(not default):
            a_in.set()
            b_in.wait(timeout=30)
        a_out.set()

    def b() -> None:
        a_in.wait(timeout=30)
        with flag(not default):
            b_in.set()
            a_out.wait(timeout=30)

    threads = [threading.Thread(target=f) for f in (a, b)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert flag.on() == default
    assert in_thread(flag.on) == default


def test_a_setting_class_defined_later_is_per_thread_too() -> None:
    class late_flag(gpytorch.settings._feature_flag):
        _default = False
        _state = None

    assert isinstance(late_flag.__dict__["_state"], PerThread)
    with late_flag(True):
        assert late_flag.on()
        assert in_thread(late_flag.on) is False
    assert not late_flag.on()
