"""/api/v1/designs — named controller designs: save, list, rename, delete, re-apply."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Response

from server.deps import LiveDep, StoreDep
from server.errors import Refused
from server.routers import COMMON_RESPONSES, PROTECTED
from server.schemas.analysis import RefusalOut
from server.schemas.controller import ControllerConfig
from server.schemas.designs import DesignIn, DesignOut, DesignUpdate
from server.store import DuplicateName

router = APIRouter(
    prefix="/designs", tags=["designs"], dependencies=PROTECTED, responses=COMMON_RESPONSES
)

DesignId = Annotated[int, Path(ge=1, le=2**62)]
_404 = {404: {"description": "No such design"}}
_409 = {409: {"model": RefusalOut, "description": "Name taken, or the design is unsafe to apply"}}


def _get(store, design_id: int) -> dict:
    d = store.get_design(design_id)
    if d is None:
        raise HTTPException(404, f"design {design_id} not found")
    return d


@router.get("", response_model=list[DesignOut], summary="All saved designs")
def list_designs(store: StoreDep) -> list[dict]:
    return store.list_designs()


@router.post(
    "",
    response_model=DesignOut,
    status_code=201,
    responses=_409,
    summary="Save a design (the active controller unless one is given)",
)
def create_design(body: DesignIn, store: StoreDep, live: LiveDep) -> dict:
    controller = body.controller or live.controller
    try:
        return store.create_design(body.name, controller.model_dump(), body.notes)
    except DuplicateName as exc:
        raise Refused(str(exc)) from None


@router.get("/{design_id}", response_model=DesignOut, responses=_404)
def get_design(design_id: DesignId, store: StoreDep) -> dict:
    return _get(store, design_id)


@router.put("/{design_id}", response_model=DesignOut, responses={**_404, **_409})
def update_design(design_id: DesignId, body: DesignUpdate, store: StoreDep) -> dict:
    try:
        d = store.update_design(
            design_id,
            name=body.name,
            notes=body.notes,
            controller=body.controller.model_dump() if body.controller else None,
        )
    except DuplicateName as exc:
        raise Refused(str(exc)) from None
    if d is None:
        raise HTTPException(404, f"design {design_id} not found")
    return d


@router.delete("/{design_id}", status_code=204, responses=_404, response_class=Response)
def delete_design(design_id: DesignId, store: StoreDep) -> Response:
    if not store.delete_design(design_id):
        raise HTTPException(404, f"design {design_id} not found")
    return Response(status_code=204)


@router.post(
    "/{design_id}/apply",
    response_model=ControllerConfig,
    responses={**_404, **_409},
    summary="Make a saved design the active controller (safety-checked)",
)
def apply_design(design_id: DesignId, store: StoreDep, live: LiveDep) -> ControllerConfig:
    d = _get(store, design_id)
    try:
        controller = ControllerConfig.model_validate(d["controller"])
    except Exception as exc:  # noqa: BLE001 - stored under older bounds
        raise Refused(f"design {design_id} is no longer valid: {exc}") from None
    live.apply(controller=controller)
    return live.controller
