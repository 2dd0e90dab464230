"""The one JSON encoder: every JSON the project writes (API responses, stream messages, the
CLI's ``--json`` output, report files) goes through :func:`dumps`.

orjson writes a non-finite float (NaN, ±∞) as ``null`` — the only JSON for "no number"
(∞ here means "no bound", e.g. an unbounded stable K_C range) — and, with
``OPT_SERIALIZE_NUMPY``, encodes NumPy arrays and scalars natively, so no caller cleans or
converts its data before encoding.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import orjson

__all__ = ["dumps", "dumps_text", "jsonable", "fields_dict", "OPTIONS"]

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


_INT64 = (-(2**63), 2**64 - 1)  # what orjson encodes as an integer


def _big_ints_as_text(o: Any) -> Any:
    """``o`` with integers beyond 64 bits as their decimal text (orjson refuses them; they
    only occur where input is echoed, e.g. a 422 naming a client's out-of-range value)."""
    if isinstance(o, int) and not isinstance(o, bool) and not (_INT64[0] <= o <= _INT64[1]):
        return str(o)
    if isinstance(o, dict):
        return {k: _big_ints_as_text(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_big_ints_as_text(v) for v in o]
    return o


def dumps(obj: Any, *, indent: bool = False) -> bytes:
    """``obj`` as UTF-8 JSON bytes; NaN/±∞ → null, NumPy encoded natively, integers beyond
    64 bits as text."""
    option = OPTIONS | (orjson.OPT_INDENT_2 if indent else 0)
    try:
        return orjson.dumps(obj, default=_default, option=option)
    except orjson.JSONEncodeError as exc:
        if "64-bit" not in str(exc):
            raise
        return orjson.dumps(_big_ints_as_text(obj), default=_default, option=option)


def dumps_text(obj: Any, *, indent: bool = False) -> str:
    """:func:`dumps` as ``str`` (for printing and text files)."""
    return dumps(obj, indent=indent).decode("utf-8")


def jsonable(obj: Any) -> Any:
    """``obj`` as the plain JSON value it encodes to (decoded again): for the few places
    that must hand a JSON-ready value to code that encodes with another library."""
    return orjson.loads(dumps(obj))


def fields_dict(obj: Any, **values: Any) -> dict:
    """Dataclass ``obj``'s fields as a dict in declaration order, each value as it is (not
    copied or recursed into, unlike :func:`dataclasses.asdict`): what a ``to_dict`` returns
    before encoding. ``values`` replace some (e.g. a nested object by its ``to_dict()``)
    and add keys after the fields."""
    return {**{f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}, **values}
