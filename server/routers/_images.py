"""Encoding a frame as PNG (afmhot, Pillow), .npy or Gwyddion .gsf."""

from __future__ import annotations

import io
from typing import Literal

import numpy as np
from fastapi.responses import Response

from afmcore.colormap import to_rgb
from server.gsf import write_gsf
from server.store import encode_npy

ImageFormat = Literal["png", "npy", "gsf"]

MEDIA = {"png": "image/png", "npy": "application/octet-stream", "gsf": "application/octet-stream"}


def png_bytes(image: np.ndarray, colormap: str = "afmhot") -> bytes:
    """The frame colour-mapped (:mod:`afmcore.colormap`, the dashboard's colours) from its
    0.5–99.5 percentile range, NaN (unscanned) in the no-data colour, encoded by Pillow."""
    from PIL import Image

    rgb = to_rgb(np.asarray(image, dtype=float), name=colormap)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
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
