"""Runs: one per completed frame."""

from __future__ import annotations

from server.schemas.common import ResponseModel

__all__ = ["RunOut"]


class RunOut(ResponseModel):
    id: int
    created_at: float
    frame_id: int
    controller: dict
    scan: dict
    metrics: dict
    info: dict
    image_shape: list[int]
