"""Validation at the boundary: every constraint is declared beside the field it constrains.

A config class or ``Params`` struct declares a field's valid range with ``checked``::

    @struct.dataclass
    class SimParams:
        dt: float = checked(0.1, Range(0.0, 1.0, low_open=True), "s")

and one function, ``validate(obj)``, checks every declared field (recursing into nested structs)
and the struct's own cross-field rule (``Validated.check``). The CLIs, the Gymnasium adapter and
the Python API (``envs.make``, the scenario builders, ``runner.build``) all call it where a value
enters, so a bad value is one line naming the field, the value and what is allowed
(``ValidationError``), before anything is compiled or written. Inside ``jit`` nothing is checked
again: traced values are skipped.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np


class ValidationError(ValueError):
    """A value outside what a field allows: printed as one line, exit status 2."""


@dataclasses.dataclass(frozen=True)
class Range:
    """A finite number (or every element of an array) in [low, high]; an open end excludes the
    bound, ``None`` leaves that side unbounded; ``integer`` asks for whole numbers."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    integer: bool = False

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            return f"{kind} in {left}{self.low:g}, {self.high:g}{right}"
        if self.low is not None:
            return f"{kind} {'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None:
            return f"{kind} {'<' if self.high_open else '<='} {self.high:g}"
        return kind

    def holds(self, value) -> bool:
        """Whether ``value`` is allowed. Non-integer values are judged as the float32 the
        simulator computes with: 1e-300 is 0 there, and 1e39 is infinite."""
        try:
            with np.errstate(over="ignore"):
                x = np.asarray(value, dtype=np.float64 if self.integer else np.float32)
        except (TypeError, ValueError, OverflowError):
            return False
        if x.dtype == object or not np.all(np.isfinite(x)):
            return False
        if x.size == 0:
            return True  # an empty tuple (e.g. no hidden layers) has nothing out of range
        kind = np.asarray(value).dtype
        if isinstance(value, bool) or kind == np.bool_:
            return False
        if self.integer and not np.issubdtype(kind, np.integer):
            return False  # 2.0 is not a count: it would fail later, where a shape is built
        if self.low is not None and not np.all(x > self.low if self.low_open else x >= self.low):
            return False
        return self.high is None or bool(np.all(x < self.high if self.high_open
                                                else x <= self.high))


POSITIVE = Range(0.0, low_open=True)
NON_NEGATIVE = Range(0.0)
NEGATIVE = Range(high=0.0, high_open=True)
FRACTION = Range(0.0, 1.0)
POSITIVE_INT = Range(1, integer=True)
NON_NEGATIVE_INT = Range(0, integer=True)
FINITE = Range()


def checked(default=dataclasses.MISSING, allowed: Range = FINITE, unit: str = "", **kwargs):
    """A dataclass field whose value must satisfy ``allowed`` (``unit`` is for the message)."""
    metadata = {**kwargs.pop("metadata", {}), "check": allowed, "unit": unit}
    if callable(default) and not isinstance(default, int | float):
        return dataclasses.field(default_factory=default, metadata=metadata, **kwargs)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


class Validated:
    """Mixin of structs with a rule across fields (e.g. the vehicles must fit on the ring):
    ``check`` raises ``ValidationError``; ``validate`` calls it after the field checks."""

    def check(self) -> None:
        """Cross-field constraints; per-field ranges are declared with ``checked``."""


def is_traced(value) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(value))


def fail(name: str, value, allowed: str) -> ValidationError:
    """The one-line error for field ``name``."""
    return ValidationError(f"{name} = {format_value(value)}: must be {allowed}")


def format_value(value) -> str:
    """A value as the user wrote it: 0.1, nan, -260, [1, 2], 'abc'."""
    if isinstance(value, str):
        return repr(value)
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        return repr(value)
    if array.dtype == object:
        return repr(value)
    if array.ndim == 0:
        item = array.item()
        return f"{item:g}" if isinstance(item, float) else str(item)
    if array.size <= 8:
        return "[" + ", ".join(format_value(v) for v in array.reshape(-1)) + "]"
    return f"array of shape {array.shape}"


def validate(obj: Any, prefix: str = "") -> None:
    """Check every ``checked`` field of the dataclass ``obj`` (and of the dataclasses nested in
    it), then its ``Validated.check``; raise ``ValidationError`` naming ``prefix + field``.
    Traced values (inside ``jit``) are not checked."""
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        return
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        allowed = f.metadata.get("check")
        if allowed is not None and not is_traced(value) and not allowed.holds(value):
            unit = f" ({f.metadata['unit']})" if f.metadata.get("unit") else ""
            raise fail(name, value, allowed.describe() + unit)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            validate(value, f"{name}.")
    if isinstance(obj, Validated) and not is_traced(obj):
        obj.check()
