"""Encoding a frame as PNG (colour-mapped, µm scale bar, metadata), .npy or Gwyddion .gsf,
and the metadata every export carries.

The PNG is for people: the frame colour-mapped (:mod:`afmcore.colormap`, the dashboard's
colours) from its robust range, enlarged by whole pixels to at least
:data:`PNG_MIN_WIDTH_PX`, with a white strip below holding a black scale bar of a 1-2-5
length in µm, and the metadata as PNG text chunks. The .npy and .gsf files are the raw
deflection (V) as the scanner recorded it; the .gsf header carries the same metadata.

Metadata (:func:`frame_metadata`): ``mode``, ``scan_rate_hz``, ``scan_size_um``,
``e_max_pct`` (the frame's worst line), ``e_max_median_pct``, ``e_max_last_line_pct``,
``controller`` (JSON), ``run_id``, ``frame_id``, ``z_units`` (of the data: V) and, when
the active scanner knows its deflection sensitivity (the twin: ``afmcore.twin.profile``
``imaging.deflection_v_per_nm``), ``deflection_v_per_nm`` and ``setpoint_nm`` — the
height is then h = V / deflection_v_per_nm − setpoint_nm (nm).

A PNG's colours and caption show the height in nm when it is known, else the deflection
in V; its ``z_units`` (``nm`` or ``V``), ``z_quantity``, ``z_min`` and ``z_max`` say which,
in the caption's units (``z_min_v``/``z_max_v`` are the same range in V). The .gsf and .npy
hold the deflection in V (``ZUnits = V``). Every file is named after its frame
(:func:`export_name`: ``run-<id>-frame-<frame id>``), and :func:`bundle_response` puts the
PNG, .gsf, .npy and metadata of one frame snapshot in one .zip.

Channels (issue 21, :data:`CHANNEL_UNITS`): ``height`` is the deflection image above (every
frame has it); a constant-force frame also has ``topography`` (−z, nm), ``error`` (the
measured deflection error, nm) and ``force`` (the force error k·(δ − δ_set), nN). A
channel's PNG and .npy are in its unit, its .gsf in base SI (m, N) as Gwyddion prefers;
the metadata names the ``channel`` and its ``channel_unit``. The export .zip carries every
channel the frame has: ``<name>.png|gsf|npy`` (height) and ``<name>-<channel>.png|gsf|npy``.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from typing import Literal

import numpy as np
from fastapi.responses import Response

from afmcore.colormap import label_font, length_text, nice_length_um, to_rgb, value_range
from afmcore.jsonout import dumps
from server.capabilities import imaging_device
from server.gsf import write_gsf
from server.store import encode_npy

__all__ = [
    "BUNDLE_RESPONSES",
    "ImageFormat",
    "IMAGE_RESPONSES",
    "bundle_response",
    "Channel",
    "CHANNEL_UNITS",
    "channel_frame",
    "stored_channels",
    "encode_frame",
    "export_name",
    "PNG_MIN_WIDTH_PX",
    "frame_metadata",
    "image_response",
    "imaging_scale",
    "nice_length_um",
    "png_bytes",
    "png_scale_bar",
]

ImageFormat = Literal["png", "npy", "gsf"]
Channel = Literal["height", "topography", "error", "force"]

#: each image channel's unit (PNG, .npy) and, for the .gsf, (base SI unit, scale)
CHANNEL_UNITS = {"height": "V", "topography": "nm", "error": "nm", "force": "nN"}
_GSF_UNITS = {"height": ("V", 1.0), "topography": ("m", 1e-9), "error": ("m", 1e-9)}
_GSF_UNITS["force"] = ("N", 1e-9)
_QUANTITY = {
    "topography": "topography (−z, nm)",
    "error": "deflection error (measured − set point, nm)",
    "force": "force error (k·(δ − δ_set), nN)",
}

MEDIA = {"png": "image/png", "npy": "application/octet-stream", "gsf": "application/octet-stream"}

PNG_MIN_WIDTH_PX = 256  # the PNG is enlarged by whole pixels to at least this width
STRIP_PX = 30  # white strip below the image: scale bar and labels
BAR_X0_PX = 8  # the scale bar's left end (pixels from the left edge)
BAR_HEIGHT_PX = 6
BAR_TOP_PX = 8  # from the top of the strip


def imaging_scale(scanner) -> dict:
    """The active scanner's deflection sensitivity, where it is known.

    The twin knows it (``profile.imaging.deflection_v_per_nm``, V/nm, and the setpoint
    ``setpoint_nm``); a bridged instrument does not (both None: the image stays in V)."""
    device = imaging_device(scanner.backend)
    imaging = device.profile.imaging if device is not None else None
    v_per_nm = imaging.deflection_v_per_nm if imaging is not None else None
    setpoint = imaging.setpoint_nm if imaging is not None else None
    known = isinstance(v_per_nm, int | float) and math.isfinite(v_per_nm) and v_per_nm > 0
    return {
        "z_units": "V",
        "deflection_v_per_nm": float(v_per_nm) if known else None,
        "setpoint_nm": float(setpoint) if known and isinstance(setpoint, int | float) else None,
        "height_known": bool(known),
        "backend": scanner.backend.name,
    }


def frame_metadata(
    frame: dict, run: dict | None, scale: dict | None, source: str = "latest"
) -> dict:
    """What a PNG's text chunks, a .gsf header and ``GET /image/meta`` say about a frame.

    ``run`` is the stored run (controller, scan, metrics), when the frame is one; the
    scale applies only when the run was recorded by the active scanner's backend."""
    run = run or {}
    scan = run.get("scan") or {}
    ctrl = run.get("controller") or frame.get("controller") or {}
    metrics = run.get("metrics") or frame.get("metrics") or {}
    scale = dict(scale or {})
    recorded_by = (run.get("info") or {}).get("backend")
    if recorded_by is not None and scale.get("backend") not in (None, recorded_by):
        scale.update(deflection_v_per_nm=None, setpoint_nm=None, height_known=False)
    img = np.asarray(frame["image"])
    out = {
        "source": source,
        "run_id": frame.get("run_id"),
        # the frame's own id: a run's record may already describe a newer frame
        "frame_id": frame.get("frame_id", run.get("frame_id")),
        "mode": ctrl.get("mode") or frame.get("mode"),
        "scan_rate_hz": scan.get("scan_rate_hz", frame.get("scan_rate_hz")),
        "scan_size_um": float(frame["scan_size_um"]),
        "pixels": int(img.shape[1]),
        "lines": int(img.shape[0]),
        # the frame's worst line (Eq. 14); the last line's is what the stream showed last
        "e_max_pct": metrics.get("frame_e_max_pct"),
        "e_max_median_pct": metrics.get("frame_e_max_median_pct"),
        "e_max_last_line_pct": metrics.get("e_max_pct"),
        "controller": ctrl or None,
        "z_units": "V",
        "deflection_v_per_nm": scale.get("deflection_v_per_nm"),
        "setpoint_nm": scale.get("setpoint_nm"),
        "height_known": bool(scale.get("height_known")),
    }
    if frame.get("lines_done") is not None:  # a frame in progress
        out["lines_done"] = int(frame["lines_done"])
    channel = frame.get("channel", "height")
    out["imaging"] = (
        frame.get("imaging")
        or (run.get("info") or {}).get("imaging")
        or (scan.get("imaging", "constant_height"))
    )
    out["channels"] = ["height", *(frame.get("channels") or {})]
    out["channel"] = channel
    out["channel_unit"] = CHANNEL_UNITS[channel]
    if channel != "height":  # in its own unit: no deflection scale applies
        out.update(
            z_units=CHANNEL_UNITS[channel],
            deflection_v_per_nm=None,
            setpoint_nm=None,
            height_known=False,
        )
    return out


def channel_frame(frame: dict, channel: str) -> dict:
    """``frame`` with its ``channel`` as the image (``height``: the frame as it is); a 404
    naming ``channel`` when the frame has no such channel (the z channels exist only for
    constant-force frames)."""
    if channel == "height":
        return frame
    img = (frame.get("channels") or {}).get(channel)
    if img is None:
        from fastapi import HTTPException

        have = ", ".join(["height", *(frame.get("channels") or {})])
        raise HTTPException(
            404,
            f"channel {channel!r}: this frame has no {channel} image (the z channels exist "
            f"only for constant_force frames); its channels: {have}",
        )
    return {**frame, "image": img, "channel": channel}


def export_name(meta: dict) -> str:
    """The file name (without extension) of an export of the frame ``meta`` describes:
    ``run-<run id>-frame-<frame id>`` for a stored frame, ``frame-<frame id>-live-<lines
    done>of<lines>`` for one in progress, ``sample-preview`` for the sample preview."""
    run_id, frame_id = meta.get("run_id"), meta.get("frame_id")
    if run_id is not None:
        return f"run-{run_id}" + (f"-frame-{frame_id}" if frame_id is not None else "")
    if frame_id is not None:
        done = meta.get("lines_done")
        return f"frame-{frame_id}-live" + (f"-{done}of{meta.get('lines')}" if done else "")
    return "sample-preview"


def png_scale_bar(size_um: float, width_px: int) -> tuple[float, int]:
    """(bar length in µm, bar length in pixels) for an image ``width_px`` wide showing
    ``size_um``: the pixel length is bar_um / size_um · width_px, rounded."""
    bar_um = nice_length_um(size_um)
    return bar_um, max(1, int(round(bar_um / size_um * width_px)))


def _text_value(v) -> str:
    if isinstance(v, dict | list):
        return json.dumps(v, separators=(",", ":"), allow_nan=False, sort_keys=True)
    if isinstance(v, float):
        return repr(v)
    return str(v)


def png_bytes(
    image: np.ndarray,
    size_um: float | None = None,
    meta: dict | None = None,
    colormap: str = "afmhot",
) -> bytes:
    """The frame as a PNG: colour-mapped from its robust range (NaN in the no-data colour)
    and — with ``size_um`` — enlarged by a whole factor to ≥ :data:`PNG_MIN_WIDTH_PX` with
    a strip below holding the µm scale bar (left end at :data:`BAR_X0_PX`) and the z range.
    ``meta`` goes into text chunks (iTXt, UTF-8), dicts as JSON."""
    from PIL import Image, ImageDraw
    from PIL.PngImagePlugin import PngInfo

    z = np.asarray(image, dtype=float)
    lo, hi = value_range(z)
    rgb = to_rgb(z, lo, hi, name=colormap)
    h, w = rgb.shape[:2]
    k = 1 if size_um is None else max(1, math.ceil(PNG_MIN_WIDTH_PX / w))
    if k > 1:
        rgb = np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)
    h, w = rgb.shape[:2]
    info = PngInfo()
    meta = dict(meta or {})
    meta.setdefault("Software", "AFMTune")
    v_per_nm = meta.get("deflection_v_per_nm")
    unit = meta.get("channel_unit")
    if unit not in (None, "V"):  # a z channel (nm, nN): its values are in its unit
        z_lo, z_hi, z_unit = lo, hi, unit
    elif isinstance(v_per_nm, int | float) and v_per_nm > 0 and meta.get("height_known", True):
        # the caption says nm: so do the colour range's metadata (h = V / (V/nm) − setpoint)
        sp = float(meta.get("setpoint_nm") or 0.0)
        z_lo, z_hi, z_unit = lo / v_per_nm - sp, hi / v_per_nm - sp, "nm"
    else:
        z_lo, z_hi, z_unit = lo, hi, "V"
    meta.update(
        colormap=colormap,
        z_units=z_unit,  # of the colours, the caption and z_min/z_max
        z_quantity=_QUANTITY.get(meta.get("channel"))
        or ("height" if z_unit == "nm" else "deflection"),
        z_min=z_lo,
        z_max=z_hi,
        z_min_v=lo,
        z_max_v=hi,
    )
    if size_um is None:
        canvas = Image.fromarray(rgb)
    else:
        canvas = Image.new("RGB", (w, h + STRIP_PX), (255, 255, 255))
        canvas.paste(Image.fromarray(rgb), (0, 0))
        d = ImageDraw.Draw(canvas)
        font = label_font(12)
        bar_um, bar_px = png_scale_bar(float(size_um), w)
        y0 = h + BAR_TOP_PX
        d.rectangle([BAR_X0_PX, y0, BAR_X0_PX + bar_px - 1, y0 + BAR_HEIGHT_PX - 1], fill=(0, 0, 0))
        label = length_text(bar_um)
        d.text((BAR_X0_PX + bar_px + 6, y0 - 4), label, fill=(0, 0, 0), font=font)
        z_txt = f"z {z_lo:.3g}…{z_hi:.3g} {z_unit}"
        x_z = w - 4 - font.getlength(z_txt)
        if x_z > BAR_X0_PX + bar_px + 12 + font.getlength(label):
            d.text((x_z, y0 - 4), z_txt, fill=(70, 70, 70), font=font)
        meta.update(scale_bar_um=bar_um, scale_bar_px=bar_px, um_per_px=float(size_um) / w)
    for key, v in meta.items():
        if v is not None:
            info.add_itxt(str(key), _text_value(v))
    buf = io.BytesIO()
    canvas.save(buf, format="PNG", pnginfo=info)
    return buf.getvalue()


def _gsf_extra(meta: dict) -> dict:
    out = {}
    for key, v in meta.items():
        if v is None or key in ("scan_size_um", "pixels", "lines"):
            continue  # sizes are XReal/YReal/XRes/YRes
        text = _text_value(v)
        if "\n" in text or "\x00" in text or "=" in text:
            text = text.replace("\n", " ").replace("\x00", "").replace("=", ":")
        out[key] = text
    return out


def encode_frame(frame: dict, fmt: str, name: str, meta: dict | None = None) -> bytes:
    """The bytes of ``frame`` as ``fmt`` (png | npy | gsf), ``meta`` in the file."""
    img = np.asarray(frame["image"], dtype=np.float32)
    size_um = float(frame["scan_size_um"])
    size_m = size_um * 1e-6
    meta = meta or {}
    if fmt == "png":
        return png_bytes(img, size_um, meta)
    if fmt == "npy":
        return encode_npy(img)
    channel = frame.get("channel", "height")
    gsf_unit, scale = _GSF_UNITS[channel]
    what = "deflection" if channel == "height" else channel
    return write_gsf(
        np.nan_to_num(img, nan=0.0) * np.float32(scale),
        size_m,
        size_m,
        z_units=gsf_unit,
        title=f"AFMTune {name} {what}",
        x_offset_m=-size_m / 2,
        y_offset_m=-size_m / 2,
        extra={**_gsf_extra(meta), **_gsf_unit_fields(channel), "scan_size_um": repr(size_um)},
    )


def _gsf_unit_fields(channel: str) -> dict:
    """A channel's .gsf holds base SI units (``ZUnits``): its unit fields say so."""
    if channel == "height":
        return {}
    return {
        "channel": channel,
        "channel_unit": _GSF_UNITS[channel][0],
        "z_units": _GSF_UNITS[channel][0],
    }


def stored_channels(store, run_id: int, frame_id: int | None) -> dict:
    """The other channels stored with a run's frame (name → image)."""
    names = store.frame_channel_names(run_id, frame_id)
    return {n: store.get_run_image(run_id, frame_id, n) for n in names}


def _channel_meta(meta: dict, channel: str) -> dict:
    """What changes in a frame's metadata for one of its channels."""
    if channel == "height":
        return {}
    return {
        "channel": channel,
        "channel_unit": CHANNEL_UNITS[channel],
        "z_units": CHANNEL_UNITS[channel],
        "deflection_v_per_nm": None,
        "setpoint_nm": None,
        "height_known": False,
    }


def _id_headers(name: str, ext: str, meta: dict) -> dict:
    headers = {"Content-Disposition": f'attachment; filename="{name}.{ext}"'}
    for key, header in (("run_id", "X-AFM-Run-Id"), ("frame_id", "X-AFM-Frame-Id")):
        if meta.get(key) is not None:
            headers[header] = str(meta[key])
    return headers


def image_response(frame: dict, fmt: str, name: str, meta: dict | None = None) -> Response:
    meta = meta or {}
    return Response(
        content=encode_frame(frame, fmt, name, meta),
        media_type=MEDIA[fmt],
        headers=_id_headers(name, fmt, meta),
    )


def bundle_response(frame: dict, name: str, meta: dict) -> Response:
    """One export of one frame snapshot: a .zip of ``<name>.png``, ``.gsf``, ``.npy`` and
    ``.json`` (the metadata), every file encoded from the same ``frame`` in this call, so
    that they cannot come from different frames; each carries the run and frame id."""
    files: dict[str, bytes] = {}
    described = []
    for channel in ["height", *(frame.get("channels") or {})]:
        one = channel_frame(frame, channel)
        stem = name if channel == "height" else f"{name}-{channel}"
        m = {**meta, **_channel_meta(meta, channel)}
        names = [f"{stem}.{fmt}" for fmt in ("png", "gsf", "npy")]
        for fmt, fname in zip(("png", "gsf", "npy"), names, strict=True):
            files[fname] = encode_frame(one, fmt, stem, m)
        described.append(
            {
                "channel": channel,
                "unit": CHANNEL_UNITS[channel],
                "gsf_z_units": _GSF_UNITS[channel][0],
                "files": names,
            }
        )
    doc = {
        "format": "afmtune-export/1",
        "name": name,
        "files": sorted(files),
        **meta,
        "channel_files": described,
    }
    files[f"{name}.json"] = dumps(doc)  # afmcore.jsonout: NaN and ±inf → null
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for fname, body in files.items():
            zf.writestr(fname, body)
    return Response(
        content=buf.getvalue(), media_type="application/zip", headers=_id_headers(name, "zip", meta)
    )


BUNDLE_RESPONSES = {
    200: {
        "content": {"application/zip": {"schema": {"type": "string", "format": "binary"}}},
        "description": "A .zip of <name>.png, <name>.gsf, <name>.npy and <name>.json (the "
        "metadata), all of one frame; <name> = run-<id>-frame-<frame id> (a stored frame) or "
        "frame-<frame id>-live-<lines>of<N> (the frame in progress)",
    },
    404: {"description": "No such frame"},
}


IMAGE_RESPONSES = {
    200: {
        "content": {
            "image/png": {"schema": {"type": "string", "format": "binary"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
        "description": "The frame (PNG with a µm scale bar and metadata text chunks, NumPy "
        ".npy float32, or Gwyddion Simple Field .gsf with the metadata in its header)",
    },
    404: {"description": "No such frame"},
}
