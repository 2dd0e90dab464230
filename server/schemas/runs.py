"""Runs: one per completed frame; a run can be named and pinned (kept by retention)."""

from __future__ import annotations

from pydantic import Field, field_validator

from server.schemas.common import ResponseModel, StrictModel
from server.store import RUN_NAME_MAX_CHARS, check_run_name

__all__ = ["RunOut", "RunPatch"]


class RunOut(ResponseModel):
    id: int
    created_at: float
    frame_id: int
    controller: dict
    scan: dict
    metrics: dict
    info: dict
    image_shape: list[int]
    name: str | None = None
    pinned: bool = False


class RunPatch(StrictModel):
    """Name and/or pin a run. A named or pinned run is never dropped by retention
    (``AFM_KEEP_RUNS``); ``"name": null`` removes the name."""

    name: str | None = Field(
        None,
        min_length=1,
        max_length=RUN_NAME_MAX_CHARS,
        description="1-100 characters, not blank, no control characters; null clears it",
    )
    # absent = unchanged; null is refused (a bool type with no default in the schema)
    pinned: bool = Field(
        default=None,
        description="true: never dropped by retention",
        json_schema_extra=lambda s: s.pop("default", None),
    )

    @field_validator("name")
    @classmethod
    def _check_name(cls, v: str | None) -> str | None:
        return None if v is None else check_run_name(v)
