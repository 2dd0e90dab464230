"""Base classes and small types shared by the request and response schemas."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["StrictModel", "ResponseModel", "Point", "ErrorBody"]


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
