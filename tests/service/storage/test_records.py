"""``freeze_json``: the read-only views records hold of their JSON fields."""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

import pytest

from gmmbo.service.storage.records import freeze_json, thaw_json


class _Float(float):
    """A float subclass (not a type ``json.loads`` gives): frozen as the value it is."""


@pytest.mark.parametrize(
    "value",
    [
        {"weights": [0.5, 0.5], "means": [[0.1, -0.2], [0.3, 0.4]], "note": None},
        [1, "a", True, None, 2.5, {"x": [1, [2, [3]]]}],  # scalars and containers mixed
        [[], {}, [[]]],
        (0.25, [0.5, {"y": (1, 2)}]),
        [_Float(1.5), 2.0],
        "plain",
        3,
    ],
)
def test_freeze_json_makes_every_container_read_only(value: Any) -> None:
    frozen = freeze_json(value)

    def check(node: Any) -> None:
        if isinstance(node, dict | list):
            raise AssertionError(f"a mutable container is left: {node!r}")
        if isinstance(node, MappingProxyType):
            for item in node.values():
                check(item)
        elif isinstance(node, tuple):
            for item in node:
                check(item)

    check(frozen)
    assert thaw_json(frozen) == thaw_json(value)  # the same JSON, tuples read as lists
    assert freeze_json(frozen) == frozen  # freezing a frozen value changes nothing
