"""GET /api/v1/runs, /runs/{id}, /runs/{id}/image — every completed frame, as stored
(the newest ``AFM_KEEP_RUNS`` plus every named or pinned one); PATCH /runs/{id} names or
pins a run."""

from __future__ import annotations

from typing import Annotated

from fastapi import HTTPException, Path, Query
from fastapi.responses import Response

from server.deps import ScannerDep, StoreDep
from server.errors import found
from server.routers import protected_router
from server.routers._images import (
    IMAGE_RESPONSES,
    ImageFormat,
    frame_metadata,
    image_response,
    imaging_scale,
)
from server.schemas.common import ResponseModel
from server.schemas.runs import RunOut, RunPatch

router = protected_router("runs", "/runs")

RunId = Annotated[int, Path(ge=1, le=2**62, description="run id")]
_404 = {404: {"description": "No such run"}}


class RunList(ResponseModel):
    runs: list[RunOut]
    total: int
    limit: int
    offset: int
    before_id: int | None = None
    next_before_id: int | None = None


@router.get("", response_model=RunList, summary="Runs, newest first (without images)")
def list_runs(
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    before_id: Annotated[
        int | None,
        Query(
            ge=1,
            le=2**62,
            description="cursor: only runs older than this id (pass the previous page's "
            "next_before_id; stable while new frames arrive and old runs are dropped)",
        ),
    ] = None,
) -> dict:
    runs = store.list_runs(limit, offset, before_id=before_id)
    return {
        "runs": runs,
        "total": store.count_runs(),
        "limit": limit,
        "offset": offset,
        "before_id": before_id,
        # null when this page is the last one
        "next_before_id": runs[-1]["id"] if len(runs) == limit else None,
    }


@router.get("/{run_id}", response_model=RunOut, responses=_404)
def get_run(run_id: RunId, store: StoreDep) -> dict:
    return found(store.get_run(run_id), f"run {run_id} not found")


@router.patch(
    "/{run_id}",
    response_model=RunOut,
    responses=_404,
    summary="Name and/or pin a run (named and pinned runs are kept by retention)",
)
def patch_run(run_id: RunId, body: RunPatch, store: StoreDep) -> dict:
    changes = {k: getattr(body, k) for k in body.model_fields_set}
    return found(store.update_run(run_id, **changes), f"run {run_id} not found")


@router.get(
    "/{run_id}/image",
    response_class=Response,
    responses=IMAGE_RESPONSES,
    summary="A run image (PNG with scale bar and metadata, raw .npy, or .gsf with metadata)",
)
def get_run_image(
    run_id: RunId,
    store: StoreDep,
    scanner: ScannerDep,
    format: Annotated[ImageFormat, Query(description="png | npy | gsf")] = "png",
):
    run = store.get_run(run_id)
    img = store.get_run_image(run_id) if run else None
    if run is None or img is None:
        raise HTTPException(404, f"run {run_id} not found")
    frame = {"image": img, "scan_size_um": run["scan"]["scan_size_um"], "run_id": run_id}
    meta = frame_metadata(frame, run, imaging_scale(scanner), "run")
    return image_response(frame, format, f"run-{run_id}", meta)
