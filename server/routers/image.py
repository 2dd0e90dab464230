"""GET /api/v1/image — the latest frame as PNG, .npy or Gwyddion .gsf."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import Response

from server.deps import ScannerDep, StoreDep
from server.routers import COMMON_RESPONSES, PROTECTED
from server.routers._images import IMAGE_RESPONSES, ImageFormat, image_response

router = APIRouter(tags=["image"], dependencies=PROTECTED, responses=COMMON_RESPONSES)


@router.get(
    "/image",
    response_class=Response,
    responses=IMAGE_RESPONSES,
    summary="The latest completed frame (or the frame in progress with source=live)",
)
def get_image(
    scanner: ScannerDep,
    store: StoreDep,
    format: Annotated[ImageFormat, Query(description="png | npy | gsf")] = "png",
    source: Annotated[Literal["latest", "live"], Query()] = "latest",
):
    if source == "live":
        frame = scanner.live_image()
        if frame is None:
            raise HTTPException(404, "no frame in progress")
        return image_response(frame, format, f"frame-{frame['frame_id']}-live")
    frame = scanner.latest_frame
    if frame is None:
        run_id = store.latest_run_id()
        if run_id is None:
            raise HTTPException(404, "no frame yet: start a scan")
        run = store.get_run(run_id)
        img = store.get_run_image(run_id)
        if run is None or img is None:
            raise HTTPException(404, "no frame yet: start a scan")
        frame = {"image": img, "scan_size_um": run["scan"]["scan_size_um"], "run_id": run_id}
    return image_response(frame, format, f"run-{frame.get('run_id')}")
