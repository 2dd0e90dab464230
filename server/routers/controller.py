"""GET/PUT/PATCH /api/v1/controller — the active controller, behind the safety gate."""

from __future__ import annotations

from fastapi import APIRouter

from server.deps import LiveDep
from server.routers import COMMON_RESPONSES, PROTECTED
from server.schemas.analysis import RefusalOut
from server.schemas.controller import ControllerConfig, ControllerPatch

router = APIRouter(
    prefix="/controller", tags=["controller"], dependencies=PROTECTED, responses=COMMON_RESPONSES
)

_REFUSED = {409: {"model": RefusalOut, "description": "Unsafe: unstable loop or drive over range"}}


@router.get("", response_model=ControllerConfig, summary="The active controller")
def get_controller(live: LiveDep) -> ControllerConfig:
    return live.controller


@router.put(
    "",
    response_model=ControllerConfig,
    responses=_REFUSED,
    summary="Replace the active controller (applies from the next scan line)",
)
def put_controller(body: ControllerConfig, live: LiveDep) -> ControllerConfig:
    live.apply(controller=body)
    return live.controller


@router.patch(
    "",
    response_model=ControllerConfig,
    responses=_REFUSED,
    summary="Change some fields of the active controller",
)
def patch_controller(body: ControllerPatch, live: LiveDep) -> ControllerConfig:
    live.apply(controller=body.apply_to(live.controller))
    return live.controller
