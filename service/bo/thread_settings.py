"""GPyTorch's, linear_operator's and BoTorch's settings, made per thread.

Those libraries keep each setting (``fast_pred_var``, ``lazily_evaluate_kernels``,
``cholesky_jitter``, ``max_cholesky_size``, ...) as a class attribute that its context
manager sets on entry and restores on exit, and their posterior and fitting code enters
several of them on every call. The service fits, asks and prepares suggestions on several
threads of one process, so one thread's context changed what another computed: a seeded
study's suggestion moved in its last bits, and then by O(1) a few trials later, with what
ran beside it (two identical seeded two-objective studies asked at once differed from
their first GP trial), and a thread that left its context while another was inside one
restored a stale value for everyone (seen: ``lazily_evaluate_kernels`` stuck at False).

:func:`install` makes every setting's current value per thread: a thread reads the value
the library was imported with (its default, or what ``botorch/__init__`` set at import)
until it enters a context itself, and its contexts are invisible to other threads. It
replaces each class's stored attribute (``_state``, ``_global_value``, ...) by a descriptor
that reads the calling thread's value, and the base classes' setters (``_set_state``,
``_set_value``, ...) by ones that write it; subclasses defined later get the same through
``__init_subclass__``. The libraries' own code only ever writes these attributes through
those setters (checked for the pinned versions by ``tests/bo/test_thread_settings.py``);
a direct assignment to a class attribute would put that one setting back to process-wide.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from typing import Any

import botorch.settings
import gpytorch.settings
import linear_operator.settings

#: The class attributes in which the libraries store a setting's current value.
STORED = (
    "_state",
    "_global_value",
    "_global_float_value",
    "_global_double_value",
    "_global_half_value",
    "_num_probe_vectors",
)

_local = threading.local()
_MISSING = object()
_NOTHING: dict[tuple[type, str], Any] = {}


def _values() -> dict[tuple[type, str], Any]:
    """This thread's writes, by (class written to, attribute)."""
    values: dict[tuple[type, str], Any] | None = getattr(_local, "values", None)
    if values is None:
        values = _local.values = {}
    return values


class PerThread:
    """A setting class's stored attribute: what this thread last wrote to it through the
    class's setter, else the value the class had when ``install`` ran (its own, or the one
    it inherited). Unlike a class attribute, a write to a base class is not seen by its
    subclasses (the libraries only ever set a setting on its own class). A read is on the
    hot path (a GP fit at n = 50 reads settings about 10^4 times): one thread-local lookup
    and one or two dict lookups.
    """

    def __init__(self, name: str, default: Any) -> None:
        self.name = name
        self.default = default
        self._defaults: dict[type, Any] = {}  # per owner: its class-attribute default

    def __get__(self, instance: object, owner: type | None = None) -> Any:
        owner = owner if owner is not None else type(instance)
        value = getattr(_local, "values", _NOTHING).get((owner, self.name), _MISSING)
        if value is not _MISSING:
            return value
        try:
            return self._defaults[owner]
        except KeyError:
            default = self._defaults[owner] = self._default_of(owner)
            return default

    def _default_of(self, owner: type) -> Any:
        for klass in owner.__mro__:
            if self.name in klass.__dict__:
                stored = klass.__dict__[self.name]
                return stored.default if isinstance(stored, PerThread) else stored
        return self.default


def _write(cls: type, name: str, value: Any) -> None:
    _values()[(cls, name)] = value


def _set_state(cls: type, state: Any) -> None:
    _write(cls, "_state", state)


def _set_value(cls: type, value: Any) -> None:
    _write(cls, "_global_value", value)


def _set_dtype_values(cls: type, float_value: Any, double_value: Any, half_value: Any) -> None:
    for name, value in (
        ("_global_float_value", float_value),
        ("_global_double_value", double_value),
        ("_global_half_value", half_value),
    ):
        if value is not None:
            _write(cls, name, value)


def _set_num_probe_vectors(cls: type, value: Any) -> None:
    _write(cls, "_num_probe_vectors", value)


def _convert(cls: type) -> None:
    """Replace ``cls``'s own stored attributes by :class:`PerThread` descriptors."""
    for name in STORED:
        if name in cls.__dict__ and not isinstance(cls.__dict__[name], PerThread):
            setattr(cls, name, PerThread(name, cls.__dict__[name]))


def _init_subclass(cls: type, **kwargs: Any) -> None:
    _convert(cls)


def _subclasses(cls: type) -> Iterator[type]:
    sub: type
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


#: The base classes of the settings, with the setters their subclasses inherit.
BASES: tuple[tuple[type, dict[str, Any]], ...] = (
    (gpytorch.settings._feature_flag, {"_set_state": _set_state}),
    (gpytorch.settings._value_context, {"_set_value": _set_value}),
    (gpytorch.settings._dtype_value_context, {"_set_value": _set_dtype_values}),
    (gpytorch.settings.fast_pred_var, {"_set_num_probe_vectors": _set_num_probe_vectors}),
    (linear_operator.settings._feature_flag, {"_set_state": _set_state}),
    (linear_operator.settings._value_context, {"_set_value": _set_value}),
    (linear_operator.settings._dtype_value_context, {"_set_value": _set_dtype_values}),
    (botorch.settings._Flag, {"_set_state": _set_state}),
)

_installed = False
_install_lock = threading.Lock()


def setting_classes() -> list[type]:
    """Every settings class of the three libraries defined so far (bases included)."""
    seen: dict[type, None] = {}
    for base, _ in BASES:
        seen[base] = None
        for sub in _subclasses(base):
            seen[sub] = None
    return list(seen)


def install() -> None:
    """Make the settings per thread (idempotent; the BO layer calls it on import)."""
    global _installed
    with _install_lock:
        if _installed:
            return
        for base, setters in BASES:
            for name, setter in setters.items():
                setattr(base, name, classmethod(setter))
            base.__init_subclass__ = classmethod(_init_subclass)  # type: ignore[assignment]
        for cls in setting_classes():
            _convert(cls)
        _installed = True
