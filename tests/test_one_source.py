"""Names defined once: the wire schema's Literals are the kernels and goals everywhere.

The other halves of "one source of truth" (issue 12): one pick-freeze estimator
(``tests/simulator/test_pick_freeze.py``) and the C-vine, whose maps exist once per array
library (``tests/bo/test_space.py`` checks that the simulator's numpy map and the schema's
pure-Python inverse agree with the service's torch ones).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path
from typing import Literal, get_args, get_origin

import benchmarks.stability
from benchmarks import divergence
from gmmbo.client import schema
from gmmbo.commands import optimize
from gmmbo.service.bo import model, space, suggest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_FOLDERS = ("client", "commands", "service", "simulator")


def test_kernel_names_come_from_the_wire_schema() -> None:
    fitted = get_args(schema.FittedKernelName)
    assert get_args(schema.KernelName) == ("auto", *fitted)
    assert fitted == model.KERNEL_NAMES
    assert get_args(schema.KernelName) == optimize.KERNELS


def test_goals_and_space_kinds_come_from_the_wire_schema() -> None:
    assert suggest.Goal is schema.Goal
    hints = space.PolicySpace.__annotations__
    assert (hints["covariance"], hints["weights"]) == ("CovarianceKind", "WeightsKind")
    assert space.CovarianceKind is schema.CovarianceKind
    assert space.WeightsKind is schema.WeightsKind


def test_the_kl_divergences_live_with_the_benchmark_that_uses_them() -> None:
    assert importlib.util.find_spec("gmmbo.service.bo.kernels.divergence") is None
    assert benchmarks.stability.divergence_matrix is divergence.divergence_matrix


def _string_literals(path: Path) -> list[tuple[int, frozenset[str]]]:
    """Every ``Literal["a", "b", ...]`` of strings spelled out in ``path``: (line, values)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Subscript) and getattr(node.value, "id", None) == "Literal":
            items = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
            if all(isinstance(i, ast.Constant) and isinstance(i.value, str) for i in items):
                found.append((node.lineno, frozenset(i.value for i in items)))  # type: ignore[attr-defined]
    return found


def _values(alias: object) -> frozenset[str]:
    """The strings of a (possibly nested) ``Literal`` alias."""
    out: set[str] = set()
    for arg in get_args(alias):
        out |= _values(arg) if get_origin(arg) is Literal else {arg}
    return frozenset(out)


def test_no_module_spells_a_wire_literal_again() -> None:
    """The schema's vocabularies (kernels, goals, statuses, suggesters, constraint
    relations, ...) are imported where they are used, never written out a second time."""
    schema_path = ROOT / "client" / "schema.py"
    wire = {values for _, values in _string_literals(schema_path)}
    wire |= {_values(obj) for obj in vars(schema).values() if get_origin(obj) is Literal}
    assert len(wire) > 10, wire  # the scan sees the schema's Literals
    again = [
        f"{path.relative_to(ROOT)}:{line}: {sorted(values)}"
        for folder in PACKAGE_FOLDERS
        for path in sorted((ROOT / folder).rglob("*.py"))
        if path != schema_path
        for line, values in _string_literals(path)
        if values in wire
    ]
    assert again == []
