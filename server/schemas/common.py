"""Base classes and small types shared by the request and response schemas."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema

__all__ = ["StrictModel", "ResponseModel", "Point", "ErrorBody", "Int", "bounded_int"]


def _integral(v):
    # JSON Schema counts 11.0 as an integer; accept it, still refuse 11.5, "11" and true
    if isinstance(v, float) and v.is_integer() and abs(v) < 2**63:
        return int(v)
    return v


#: An integer that also accepts an integral JSON number such as ``11.0``.
Int = Annotated[int, BeforeValidator(_integral)]


def bounded_int(lo: int, hi: int):
    """``Int`` in [lo, hi], with the bounds in the JSON schema even inside ``X | None``."""
    return Annotated[
        int,
        BeforeValidator(_integral),
        Field(ge=lo, le=hi),
        WithJsonSchema({"type": "integer", "minimum": lo, "maximum": hi}),
    ]


class StrictModel(BaseModel):
    """Request bodies: unknown fields, NaN/±Inf and type coercion (e.g. "1" for 1) refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class ResponseModel(BaseModel):
    """Response bodies (never contain non-finite numbers; those are sent as null)."""

    model_config = ConfigDict(extra="allow")


#: A complex number as [re, im] (Hz for roots).
Point = Annotated[list[float], Field(min_length=2, max_length=2)]


class ErrorBody(BaseModel):
    detail: object
