"""Argument checks shared by afmcore's public functions.

Every check is written as ``if not (lo <= v <= hi)`` so that NaN fails it, and every
error is a :class:`~afmcore.errors.ParameterError` naming the argument.
"""

from __future__ import annotations

import math
from numbers import Real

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
