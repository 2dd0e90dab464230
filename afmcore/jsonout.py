"""The one JSON encoder: every JSON the project writes (API responses, stream messages, the
CLI's ``--json`` output, report files) goes through :func:`dumps`.

orjson writes a non-finite float (NaN, ±∞) as ``null`` — the only JSON for "no number"
(∞ here means "no bound", e.g. an unbounded stable K_C range) — and, with
``OPT_SERIALIZE_NUMPY``, encodes NumPy arrays and scalars natively, so no caller cleans or
converts its data before encoding.
"""

from __future__ import annotations

from typing import Any

import orjson

__all__ = ["dumps", "dumps_text", "jsonable", "OPTIONS"]

#: NumPy arrays/scalars natively; non-string dict keys (ints, enums) as strings
OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _default(o: Any) -> Any:
    # what orjson cannot encode natively: sets/tuples of numbers are handled, but e.g. a
    # pydantic model or a complex number is not; models dump themselves, the rest is an error
    dump = getattr(o, "model_dump", None)
    if callable(dump):
        return dump(mode="python")
    if isinstance(o, complex):
        return [o.real, o.imag]
    raise TypeError(f"cannot encode {type(o).__name__} as JSON")


def dumps(obj: Any, *, indent: bool = False) -> bytes:
    """``obj`` as UTF-8 JSON bytes; NaN/±∞ → null, NumPy encoded natively."""
    option = OPTIONS | (orjson.OPT_INDENT_2 if indent else 0)
    return orjson.dumps(obj, default=_default, option=option)


def dumps_text(obj: Any, *, indent: bool = False) -> str:
    """:func:`dumps` as ``str`` (for printing and text files)."""
    return dumps(obj, indent=indent).decode("utf-8")


def jsonable(obj: Any) -> Any:
    """``obj`` as the plain JSON value it encodes to (decoded again): for the few places
    that must hand a JSON-ready value to code that encodes with another library."""
    return orjson.loads(dumps(obj))
