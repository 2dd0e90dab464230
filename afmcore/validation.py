"""Argument checks shared by afmcore's public functions.

Every check is written as ``if not (lo <= v <= hi)`` so that NaN fails it, and every
error is a :class:`~afmcore.errors.ParameterError` naming the argument.

A parameter dataclass declares each field's check beside its default with :func:`checked`;
deriving from :class:`CheckedFields` runs them all after ``__init__``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from numbers import Real
from typing import Any, ClassVar

import numpy as np

from afmcore.errors import ParameterError


def check_finite_scalar(value, name: str) -> float:
    """Return ``value`` as float; raise ParameterError naming ``name`` if not a finite real."""
    if isinstance(value, bool) or not isinstance(value, Real | np.floating | np.integer):
        raise ParameterError(name, f"expected a real number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v):
        raise ParameterError(name, f"must be finite, got {v}")
    return v


def check_positive(value, name: str) -> float:
    v = check_finite_scalar(value, name)
    if not (v > 0):
        raise ParameterError(name, f"must be > 0, got {v}")
    return v


def check_nonnegative(value, name: str) -> float:
    v = check_finite_scalar(value, name)
    if not (v >= 0):
        raise ParameterError(name, f"must be >= 0, got {v}")
    return v


def check_range(value, name: str, lo: float, hi: float) -> float:
    v = check_finite_scalar(value, name)
    if not (lo <= v <= hi):
        raise ParameterError(name, f"must be in [{lo}, {hi}], got {v}")
    return v


def check_int(value, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ParameterError(name, f"expected an integer, got {type(value).__name__}")
    v = int(value)
    if not (lo <= v <= hi):
        raise ParameterError(name, f"must be in [{lo}, {hi}], got {v}")
    return v


def check_finite_array(arr, name: str, ndim: int | None = None, min_len: int = 0) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number)):
        raise ParameterError(name, "expected a numeric array")
    if ndim is not None and a.ndim != ndim:
        raise ParameterError(name, f"expected {ndim}-D array, got shape {a.shape}")
    if a.size < min_len:
        raise ParameterError(name, f"needs at least {min_len} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a.ravel()))[0])
        raise ParameterError(name, f"non-finite value at index {bad}")
    return a


_CHECK = "afmcore.check"  # the dataclass field metadata key of :func:`checked`


def checked(default: Any, check: Callable[..., Any], *bounds: Any) -> Any:
    """A dataclass field defaulting to ``default`` whose value :func:`check_fields` checks
    with ``check(value, name, *bounds)`` (one of this module's ``check_*``, or any function
    of that form), e.g. ``gain: float = checked(2.22, check_range, 1e-6, 1e6)``."""
    return dataclasses.field(default=default, metadata={_CHECK: (check, bounds)})


@functools.cache
def _field_checks(cls: type, prefix: str) -> tuple:
    """(field, error name, check, bounds) of each :func:`checked` field of dataclass ``cls``
    in order; computed once per class (``dataclasses.fields`` is slow per instance)."""
    return tuple(
        (f.name, f"{prefix}.{f.name}" if prefix else f.name, *f.metadata[_CHECK])
        for f in dataclasses.fields(cls)
        if _CHECK in f.metadata
    )


def check_fields(obj: Any, prefix: str = "") -> None:
    """Check every :func:`checked` field of dataclass ``obj``, in declaration order; the
    error names the field ``"<prefix>.<name>"`` (just ``name`` when ``prefix`` is empty).
    The values are left as they are."""
    for field, name, check, bounds in _field_checks(type(obj), prefix):
        check(getattr(obj, field), name, *bounds)


class CheckedFields:
    """Base of a parameter dataclass whose :func:`checked` fields are checked after
    ``__init__`` (and so after ``dataclasses.replace``), errors naming the field
    ``"<_check_prefix>.<field>"`` (just ``field`` when the class sets no prefix). A subclass
    with checks that involve several fields overrides ``__post_init__``, calling
    ``super().__post_init__()`` first."""

    _check_prefix: ClassVar[str] = ""

    def __post_init__(self) -> None:
        check_fields(self, self._check_prefix)
