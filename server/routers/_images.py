"""Encoding a frame as PNG, .npy or Gwyddion .gsf."""

from __future__ import annotations

import io
from typing import Literal

import numpy as np
from fastapi.responses import Response

from server.gsf import write_gsf
from server.store import encode_npy

ImageFormat = Literal["png", "npy", "gsf"]

MEDIA = {"png": "image/png", "npy": "application/octet-stream", "gsf": "application/octet-stream"}


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    a = np.asarray(image, dtype=float)
    finite = np.isfinite(a)
    out = np.zeros(a.shape, dtype=np.uint8)
    if finite.any():
        lo, hi = np.percentile(a[finite], [0.5, 99.5])
        if not hi > lo:
            hi = lo + 1.0
        out[finite] = np.clip((a[finite] - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(out, mode="L").save(buf, format="PNG")
    return buf.getvalue()


def image_response(frame: dict, fmt: str, name: str) -> Response:
    img = np.asarray(frame["image"], dtype=np.float32)
    size_m = float(frame["scan_size_um"]) * 1e-6
    if fmt == "png":
        body = png_bytes(img)
    elif fmt == "npy":
        body = encode_npy(img)
    else:
        body = write_gsf(
            np.nan_to_num(img, nan=0.0),
            size_m,
            size_m,
            z_units="V",
            title=f"AFMTune {name} deflection",
            x_offset_m=-size_m / 2,
            y_offset_m=-size_m / 2,
        )
    return Response(
        content=body,
        media_type=MEDIA[fmt],
        headers={"Content-Disposition": f'attachment; filename="{name}.{fmt}"'},
    )


IMAGE_RESPONSES = {
    200: {
        "content": {
            "image/png": {"schema": {"type": "string", "format": "binary"}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
        "description": "The frame (PNG, NumPy .npy float32, or Gwyddion Simple Field .gsf)",
    },
    404: {"description": "No such frame"},
}
