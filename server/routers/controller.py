"""GET/PUT/PATCH /api/v1/controller — the active controller, behind the safety gate;
GET /controller/ilc and POST /controller/ilc/reset — the learning feedforward (mode "ilc")."""

from __future__ import annotations

from typing import Annotated

from fastapi import Query, Request
from starlette.concurrency import run_in_threadpool

from server.audit import commit_from_route
from server.capabilities import LearningBackend
from server.deps import LiveDep, ScannerDep
from server.errors import Refused
from server.routers import protected_router
from server.schemas.analysis import RefusalOut
from server.schemas.controller import ControllerApplied, ControllerConfig, ControllerPatch

router = protected_router("controller", "/controller")

# the response model of each route is its return annotation
_REFUSED = {409: {"model": RefusalOut, "description": "Unsafe: unstable loop or drive over range"}}
Bode = Annotated[bool, Query(description="include the Bode arrays in ``analysis``")]


@router.get("", summary="The active controller")
def get_controller(live: LiveDep) -> ControllerConfig:
    return live.controller


def keep_active_z(controller: ControllerConfig, live) -> ControllerConfig:
    """``controller`` with the active z loop when it was given without ``z`` (a PUT body
    or a stored design saved before z existed, or without it): the z loop is kept, not
    reset to the default; the gate then checks the kept z with the rest."""
    if "z" in controller.model_fields_set:
        return controller
    kept = controller.model_copy(update={"z": live.controller.z})
    kept.model_fields_set.add("z")
    return kept


def _applied(live, controller: ControllerConfig, bode: bool, request: Request) -> ControllerApplied:
    """Apply ``controller`` (in the thread pool; without ``z``: the active z loop kept,
    :func:`keep_active_z`) and answer it with its analysis; the change's audit entry is
    committed here, in the same thread (one hop less)."""
    controller = keep_active_z(controller, live)
    analysis = live.apply_controller(controller, bode)
    out = ControllerApplied.model_validate({**controller.model_dump(), "analysis": analysis})
    commit_from_route(request)
    return out


@router.put(
    "",
    responses=_REFUSED,
    summary="Replace the active controller (applies from the next scan line; a body without "
    "z keeps the active z loop); answers it with its analysis",
)
async def put_controller(
    request: Request, body: ControllerConfig, live: LiveDep, bode: Bode = True
) -> ControllerApplied:
    # the gate's work runs in the thread pool; the answer is checked on the loop (a plain
    # ``def`` route would hop to the pool a second time for that check)
    return await run_in_threadpool(_applied, live, body, bode, request)


@router.patch(
    "",
    responses=_REFUSED,
    summary="Change some fields of the active controller; answers it with its analysis",
)
async def patch_controller(
    request: Request, body: ControllerPatch, live: LiveDep, bode: Bode = True
) -> ControllerApplied:
    return await run_in_threadpool(
        lambda: _applied(live, body.apply_to(live.controller), bode, request)
    )


_NO_ILC = {409: {"model": RefusalOut, "description": "The backend has no learning feedforward"}}


def _backend_ilc(live, scanner, name: str) -> dict:
    """The backend's ``ilc_status`` or ``ilc_reset`` answer, with ``active``: whether the
    active controller's mode is "ilc". A backend without a learner is refused (409)."""
    backend = scanner.backend
    if not isinstance(backend, LearningBackend):
        raise Refused("this scanner backend has no learning feedforward (mode ilc)")
    out = backend.ilc_status() if name == "ilc_status" else backend.ilc_reset()
    out["active"] = live.controller.mode == "ilc"
    return out


@router.get(
    "/ilc",
    responses=_NO_ILC,
    summary='The learning feedforward (mode "ilc"): status, learned band, e_max history',
)
def get_ilc(live: LiveDep, scanner: ScannerDep) -> dict:
    return _backend_ilc(live, scanner, "ilc_status")


@router.post(
    "/ilc/reset",
    responses=_NO_ILC,
    summary="Reset learning: forget the learned feedforward, play u_opt (Eq. 9) again",
)
def reset_ilc(live: LiveDep, scanner: ScannerDep) -> dict:
    return _backend_ilc(live, scanner, "ilc_reset")
