"""/api/v1/designs — named controller designs: save, list, rename, delete, re-apply; and the
learned ILC drive kept with a design (``/designs/{id}/ilc``), restored when the design is
applied and the drive belongs to what it would learn (else 409 naming the differing field).

A design keeps the controller's ``z`` section (the z loop) when it has one: saved from the
active controller, it has; a ``controller`` given without ``z`` is stored without it, and
applying a design without ``z`` (also one saved before z existed) keeps the active z loop
instead of resetting it to the default (:func:`server.routers.controller.keep_active_z`).

A design records the plant it was made for (``plant``: the active model when it was saved,
:mod:`server.plants`). Applying it while another model is active is refused (409, code
``other_plant``, naming both); ``?activate_model=true`` makes the design's model active
and the design the controller in one step, through the gate (the pair is checked
together, so neither lands alone)."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import HTTPException, Path, Query, Response

from afmcore.errors import ParameterError
from afmcore.ilc import IlcSnapshot
from server.capabilities import LearningBackend
from server.deps import LiveDep, ScannerDep, StoreDep
from server.errors import Refused, found
from server.plants import check_plant, plant_key, plant_of
from server.routers import protected_router
from server.routers.controller import keep_active_z
from server.schemas.analysis import RefusalOut
from server.schemas.controller import ControllerConfig
from server.schemas.designs import DesignIn, DesignOut, DesignUpdate
from server.store import DuplicateName

router = protected_router("designs", "/designs")

DesignId = Annotated[int, Path(ge=1, le=2**62)]
_404 = {404: {"description": "No such design"}}
_409 = {409: {"model": RefusalOut, "description": "Name taken, or the design is unsafe to apply"}}


def _stored(controller: ControllerConfig) -> dict:
    """The JSON a design stores: ``controller`` without ``z`` when it was given without
    one (applying it then keeps the active z loop)."""
    if "z" in controller.model_fields_set:
        return controller.model_dump()
    return controller.model_dump(exclude={"z"})


def _get(store, design_id: int) -> dict:
    d = found(store.get_design(design_id), f"design {design_id} not found")
    return {**d, "plant": store.get_design_plant(design_id)}


@router.get("", response_model=list[DesignOut], summary="All saved designs")
def list_designs(store: StoreDep) -> list[dict]:
    return [{**d, "plant": store.get_design_plant(d["id"])} for d in store.list_designs()]


@router.post(
    "",
    response_model=DesignOut,
    status_code=201,
    responses=_409,
    summary="Save a design (the active controller unless one is given)",
)
def create_design(body: DesignIn, store: StoreDep, live: LiveDep) -> dict:
    snap = live.snapshot()
    # the active controller is saved whole (z included); a given one as it was given
    stored = _stored(body.controller) if body.controller else snap.controller.model_dump()
    try:
        d = store.create_design(body.name, stored, body.notes)
    except DuplicateName as exc:
        raise Refused(str(exc)) from None
    # the active model itself is stored (once), so that it can be made active again
    key = plant_key(snap.profile)
    m = store.add_model(
        snap.profile.name, snap.profile_source, snap.profile.to_dict(), key, snap.fit
    )
    pl = plant_of(snap.profile, m["id"])
    store.set_design_plant(d["id"], pl["name"], pl["plant_key"], pl["model_id"])
    return _get(store, d["id"])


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
            controller=_stored(body.controller) if body.controller else None,
        )
    except DuplicateName as exc:
        raise Refused(str(exc)) from None
    return found(d, f"design {design_id} not found")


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
def apply_design(
    design_id: DesignId,
    store: StoreDep,
    live: LiveDep,
    scanner: ScannerDep,
    activate_model: Annotated[
        bool, Query(description="make the design's model active with it (one gate check)")
    ] = False,
) -> ControllerConfig:
    d = _get(store, design_id)
    try:
        controller = ControllerConfig.model_validate(d["controller"])
    except Exception as exc:  # noqa: BLE001 - stored under older bounds
        raise Refused(f"design {design_id} is no longer valid: {exc}") from None
    controller = keep_active_z(controller, live)  # saved without z: the z loop stays
    what = f"design {design_id} ({d['name']!r})"
    profile = None
    if activate_model:
        profile, model = stored_profile_of(d["plant"], store, what)
    else:
        check_plant(d["plant"], live.profile, what, store, f"/api/v1/designs/{design_id}/apply")
    snap = _stored_snapshot(store, design_id)
    backend = scanner.backend
    learning = isinstance(backend, LearningBackend)
    if snap is not None and learning:
        try:
            backend.ilc_check_restore(snap, controller, live.scan, live.profile)
        except ParameterError as exc:
            raise Refused(
                f"design {design_id}: its learned ILC drive does not fit: {exc.field}: "
                f"{exc.reason}; nothing was changed (set the {exc.field} it was learned "
                f"with, or delete it: DELETE /designs/{design_id}/ilc)",
                reasons=[
                    {
                        "code": "ilc_key",
                        "field": exc.field,
                        "message": exc.reason,
                        "hint": "the learned drive belongs to one model, controller, sample "
                        "rate, line rate and scan size",
                    }
                ],
            ) from None
    if profile is not None:
        live.apply(
            controller=controller, profile=profile, profile_source=model["source"], fit=model["fit"]
        )
    else:
        live.apply(controller=controller)
    if snap is not None and learning:
        backend.ilc_queue_restore(snap, f"design {design_id} ({d['name']})")
    return live.controller


def _stored_snapshot(store, design_id: int) -> IlcSnapshot | None:
    raw = store.get_design_ilc(design_id)
    if raw is None:
        return None
    try:
        return IlcSnapshot.from_dict(raw)
    except (ParameterError, ValueError, TypeError) as exc:
        raise Refused(f"design {design_id}: its stored ILC drive is unreadable: {exc}") from None


#: what a design shows of its kept drive: the learner's progress, and the scan it was
#: learned on (from the snapshot's key); not the arrays
_SNAPSHOT_META = ("lines", "state", "lines_to_converge", "best_e_rms_pct")
_KEY_META = ("sample_rate_hz", "samples_per_line", "line_rate_hz", "scan_size_um")


def _snapshot_meta(snap: IlcSnapshot) -> dict:
    meta = {name: getattr(snap, name) for name in _SNAPSHOT_META}
    return meta | {name: getattr(snap.key, name) for name in _KEY_META}


@router.post(
    "/{design_id}/ilc",
    response_model=DesignOut,
    responses={**_404, **_409},
    summary="Keep the drive learned now (mode ilc) with this design",
)
def save_design_ilc(design_id: DesignId, store: StoreDep, scanner: ScannerDep) -> dict:
    d = _get(store, design_id)
    backend = scanner.backend
    if not isinstance(backend, LearningBackend):
        raise Refused("this scanner backend has no learning feedforward (mode ilc)")
    try:
        snap = backend.ilc_snapshot()
    except ParameterError as exc:
        raise Refused(f"nothing learned to keep: {exc.reason}") from None
    try:
        design = ControllerConfig.model_validate(d["controller"]).design()
    except Exception as exc:  # noqa: BLE001 - stored under older bounds
        raise Refused(f"design {design_id} is no longer valid: {exc}") from None
    if snap.key.controller != json.dumps(design.to_dict(), sort_keys=True):  # as IlcKey.build
        raise Refused(
            f"controller: the drive was learned with another controller than design "
            f"{design_id}'s (apply the design, scan in mode ilc, then keep it)",
            reasons=[{"code": "ilc_key", "field": "controller", "message": "other controller"}],
        )
    store.set_design_ilc(design_id, _snapshot_meta(snap), snap.to_dict())
    return _get(store, design_id)


@router.get(
    "/{design_id}/ilc",
    responses=_404,
    summary="The learned ILC drive kept with this design (IlcSnapshot JSON)",
)
def get_design_ilc(design_id: DesignId, store: StoreDep) -> dict:
    _get(store, design_id)
    return found(store.get_design_ilc(design_id), f"design {design_id} has no learned ILC drive")


@router.delete("/{design_id}/ilc", status_code=204, responses=_404, response_class=Response)
def delete_design_ilc(design_id: DesignId, store: StoreDep) -> Response:
    _get(store, design_id)
    if not store.delete_design_ilc(design_id):
        raise HTTPException(404, f"design {design_id} has no learned ILC drive")
    return Response(status_code=204)


def stored_profile_of(plant: dict | None, store, what: str):
    """The stored model of ``plant`` (to activate with ``what``): (profile, model row);
    409 when it was not stored (nothing to activate)."""
    from afmcore.models import ScannerProfile

    m = None
    if plant:
        if plant.get("model_id") is not None:
            m = store.get_model(plant["model_id"])
        if m is None:
            m = store.find_model(plant["plant_key"])
    if m is None and plant:
        from afmcore.models import paper_scanner_profile

        paper = paper_scanner_profile()
        if plant.get("plant_key") == plant_key(paper):
            return paper, {"source": "paper", "fit": None}
    if m is None:
        raise Refused(
            f"refused: {what} records no stored model to make active"
            + (f" (its plant {plant['name']!r} was not stored)" if plant else "")
            + "; nothing was changed"
        )
    return ScannerProfile.from_dict(m["profile"]), m
