"""GET /api/v1/image — the latest frame as PNG, .npy or Gwyddion .gsf; the frame in progress
(``source=live``); a preview of the sample the next scan will image (``source=sample``);
GET /api/v1/image/meta — what is known about that frame, with the deflection scale;
GET /api/v1/image/export — one frame's PNG, .gsf, .npy and metadata in one .zip (every
channel it has: constant-force frames add topography, error and force)."""

from __future__ import annotations

import logging
from typing import Annotated, Literal

import numpy as np
from fastapi import HTTPException, Query
from fastapi.responses import Response

from server.capabilities import sample_device
from server.deps import LiveDep, ScannerDep, StoreDep
from server.routers import protected_router
from server.routers._images import (
    BUNDLE_RESPONSES,
    IMAGE_RESPONSES,
    Channel,
    ImageFormat,
    bundle_response,
    channel_frame,
    export_name,
    frame_metadata,
    image_response,
    imaging_scale,
    stored_channels,
)
from server.schemas.common import ResponseModel

router = protected_router("image")
log = logging.getLogger("afmtune.server")

Source = Literal["latest", "live", "sample"]
SOURCE_QUERY = Query(
    description="latest: the last completed frame (or stored run); live: the frame in "
    "progress; sample: the ideal scanner's image of the sample at the current scan "
    "settings (the simulated scanner only)"
)


class ImagingScale(ResponseModel):
    z_units: str
    deflection_v_per_nm: float | None = None
    setpoint_nm: float | None = None
    height_known: bool
    backend: str | None = None


class FrameMeta(ResponseModel):
    source: str
    run_id: int | None = None
    frame_id: int | None = None
    mode: str | None = None
    scan_rate_hz: float | None = None
    scan_size_um: float
    pixels: int
    lines: int
    e_max_pct: float | None = None
    e_max_median_pct: float | None = None
    e_max_last_line_pct: float | None = None
    lines_done: int | None = None
    controller: dict | None = None
    z_units: str
    deflection_v_per_nm: float | None = None
    setpoint_nm: float | None = None
    height_known: bool


class ImageMeta(ResponseModel):
    imaging: ImagingScale
    frame: FrameMeta | None = None


def sample_preview(scanner, live) -> dict | None:
    """The deflection (V) an ideal scanner would record of the current scan's sample
    (:func:`afmcore.twin.imaging.ground_truth_image`: x = x_d, no noise), or None when the
    scanner has no sample model (a bridged instrument)."""
    device = sample_device(scanner.backend)
    if device is None:
        return None
    sample_of, profile = device.sample, device.profile
    from afmcore.trajectory import RasterScan
    from afmcore.twin.imaging import ground_truth_image

    snap = live.snapshot()
    s = snap.scan
    traced = sample_of(s.scan_size_um, s.seed)  # cached by the device (one per size, seed)
    raster = RasterScan(s.scan_size_um, s.scan_rate_hz, s.pixels, float(device.sample_rate_hz))
    img = ground_truth_image(traced, raster, profile.imaging).astype(np.float32)
    return {
        "image": img,
        "scan_size_um": s.scan_size_um,
        "pixels": s.pixels,
        "frame_id": None,
        "run_id": None,
        "mode": snap.controller.mode,
        "scan_rate_hz": s.scan_rate_hz,
        "controller": snap.controller.model_dump(),
    }


def _frame(source: str, scanner, store, live) -> tuple[dict, dict | None]:
    """(frame, stored run or None) of ``source`` — one snapshot: every file made of it
    shows the same frame; 404 when there is none."""
    if source == "live":
        frame = scanner.live_image()
        if frame is None:
            raise HTTPException(404, "no frame in progress")
        snap = live.snapshot()
        frame = {
            **frame,
            "mode": snap.controller.mode,
            "scan_rate_hz": snap.scan.scan_rate_hz,
            "controller": snap.controller.model_dump(),
        }
        return frame, None
    if source == "sample":
        try:
            frame = sample_preview(scanner, live)
        except (ValueError, ArithmeticError) as exc:
            raise HTTPException(404, f"no sample preview: {exc}") from None
        if frame is None:
            raise HTTPException(404, "no sample preview: this scanner has no sample model")
        return frame, None
    frame = scanner.latest_frame
    run_id = frame.get("run_id") if frame else store.latest_run_id()
    run = store.get_run(run_id) if run_id is not None else None
    if frame is not None and run is not None:
        # the run's record describes its newest frame, and a scan may have stored a newer
        # one since ``latest_frame`` was read: describe this frame with its own record
        record = store.get_frame(run_id, frame["frame_id"])
        if record is not None:
            run = {**run, **{k: record[k] for k in ("frame_id", "controller", "scan", "metrics")}}
            run["info"] = record["info"]
    if frame is None:
        img = store.get_run_image(run_id) if run is not None else None
        if run is None or img is None:
            raise HTTPException(404, "no frame yet: start a scan")
        frame = {
            "image": img,
            "channels": stored_channels(store, run_id, run["frame_id"]),
            "scan_size_um": run["scan"]["scan_size_um"],
            "run_id": run_id,
            "frame_id": run["frame_id"],
        }
    return frame, run


CHANNEL_QUERY = Query(
    description="height: the deflection image (every frame); topography (−z, nm), error "
    "(measured deflection error, nm), force (force error, nN): constant_force frames only "
    "(else 404 naming the channel)"
)


@router.get(
    "/image",
    response_class=Response,
    responses=IMAGE_RESPONSES,
    summary="The latest completed frame (the frame in progress with source=live, a preview "
    "of the sample with source=sample)",
)
def get_image(
    scanner: ScannerDep,
    store: StoreDep,
    live: LiveDep,
    format: Annotated[ImageFormat, Query(description="png | npy | gsf")] = "png",
    source: Annotated[Source, SOURCE_QUERY] = "latest",
    channel: Annotated[Channel, CHANNEL_QUERY] = "height",
):
    frame, run = _frame(source, scanner, store, live)
    frame = channel_frame(frame, channel)
    meta = frame_metadata(frame, run, imaging_scale(scanner), source)
    name = export_name(meta) + ("" if channel == "height" else f"-{channel}")
    return image_response(frame, format, name, meta)


@router.get(
    "/image/export",
    response_class=Response,
    responses=BUNDLE_RESPONSES,
    summary="One export of one frame: a .zip of its PNG, .gsf, .npy and metadata JSON, made "
    "of the same frame snapshot (the latest completed frame, or source=live|sample)",
)
def export_image(
    scanner: ScannerDep,
    store: StoreDep,
    live: LiveDep,
    source: Annotated[Source, SOURCE_QUERY] = "latest",
):
    frame, run = _frame(source, scanner, store, live)
    meta = frame_metadata(frame, run, imaging_scale(scanner), source)
    return bundle_response(frame, export_name(meta), meta)


@router.get(
    "/image/meta",
    response_model=ImageMeta,
    summary="The scanner's deflection scale (V/nm, when known) and the metadata of a frame "
    "(null when there is none)",
)
def get_image_meta(
    scanner: ScannerDep,
    store: StoreDep,
    live: LiveDep,
    source: Annotated[Source, SOURCE_QUERY] = "latest",
) -> dict:
    scale = imaging_scale(scanner)
    try:
        frame, run = _frame(source, scanner, store, live)
    except HTTPException:
        return {"imaging": scale, "frame": None}
    return {"imaging": scale, "frame": frame_metadata(frame, run, scale, source)}
