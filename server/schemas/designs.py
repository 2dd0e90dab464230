"""Named controller designs that can be saved and re-applied."""

from __future__ import annotations

from server.schemas.common import Name, Notes, ResponseModel, StrictModel
from server.schemas.controller import ControllerConfig

__all__ = ["DesignIn", "DesignUpdate", "DesignOut"]


class DesignIn(StrictModel):
    """A design to save. Without ``controller`` the active controller is saved."""

    name: Name
    notes: Notes = ""
    controller: ControllerConfig | None = None


class DesignUpdate(StrictModel):
    name: Name | None = None
    notes: Notes | None = None
    controller: ControllerConfig | None = None


class DesignOut(ResponseModel):
    id: int
    name: str
    notes: str
    controller: dict
    created_at: float
    updated_at: float
