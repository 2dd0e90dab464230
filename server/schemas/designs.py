"""Named controller designs that can be saved and re-applied."""

from __future__ import annotations

from pydantic import Field

from server.schemas.common import ResponseModel, StrictModel
from server.schemas.controller import ControllerConfig

__all__ = ["DesignIn", "DesignUpdate", "DesignOut"]

_NAME = Field(..., min_length=1, max_length=100, pattern=r"^[^\x00-\x1f]+$")


class DesignIn(StrictModel):
    """A design to save. Without ``controller`` the active controller is saved."""

    name: str = _NAME
    notes: str = Field("", max_length=10_000)
    controller: ControllerConfig | None = None


class DesignUpdate(StrictModel):
    name: str | None = Field(None, min_length=1, max_length=100, pattern=r"^[^\x00-\x1f]+$")
    notes: str | None = Field(None, max_length=10_000)
    controller: ControllerConfig | None = None


class DesignOut(ResponseModel):
    id: int
    name: str
    notes: str
    controller: dict
    created_at: float
    updated_at: float
