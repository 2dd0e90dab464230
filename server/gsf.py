"""Gwyddion Simple Field (.gsf) writer and reader.

Layout (Gwyddion user guide, "Simple Field Files"): the magic line
``Gwyddion Simple Field 1.0\\n``, ``name = value\\n`` header lines (UTF-8), one to four NUL
bytes so that the data starts at a multiple of 4, then XRes·YRes little-endian IEEE
float32 values, row by row (row 0 first). ``XReal``/``YReal`` are physical sizes in
``XYUnits`` (we write metres, as Gwyddion prefers base SI units).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["write_gsf", "read_gsf", "MAGIC"]

MAGIC = b"Gwyddion Simple Field 1.0\n"


def _value(v) -> str:
    s = repr(float(v)) if isinstance(v, float) else str(v)
    if "\n" in s or "\x00" in s or "=" in s:
        raise ValueError(f"gsf: header value {s!r} contains a newline, NUL or '='")
    return s


def write_gsf(
    image: np.ndarray,
    x_real_m: float,
    y_real_m: float,
    *,
    z_units: str = "V",
    title: str | None = None,
    x_offset_m: float | None = None,
    y_offset_m: float | None = None,
    extra: dict | None = None,
) -> bytes:
    """The bytes of a .gsf file holding ``image`` (rows = y, columns = x)."""
    data = np.asarray(image)
    if data.ndim != 2 or data.size == 0:
        raise ValueError(f"image: expected a non-empty 2-D array, got shape {data.shape}")
    for name, v in (("x_real_m", x_real_m), ("y_real_m", y_real_m)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be finite and > 0, got {v}")
    yres, xres = data.shape
    fields: dict[str, object] = {"XRes": xres, "YRes": yres, "XReal": x_real_m, "YReal": y_real_m}
    if x_offset_m is not None:
        fields["XOffset"] = float(x_offset_m)
    if y_offset_m is not None:
        fields["YOffset"] = float(y_offset_m)
    if title:
        fields["Title"] = title
    fields["XYUnits"] = "m"
    fields["ZUnits"] = z_units
    for k, v in (extra or {}).items():
        fields[str(k)] = v
    header = MAGIC + "".join(f"{k} = {_value(v)}\n" for k, v in fields.items()).encode("utf-8")
    pad = 4 - len(header) % 4  # one to four NULs
    return header + b"\x00" * pad + np.ascontiguousarray(data, dtype="<f4").tobytes()


def read_gsf(blob: bytes) -> tuple[np.ndarray, dict[str, str]]:
    """Parse a .gsf file (for tests and round trips)."""
    if not blob.startswith(MAGIC):
        raise ValueError("gsf: missing magic line")
    end = blob.index(b"\x00")
    meta: dict[str, str] = {}
    for line in blob[len(MAGIC) : end].decode("utf-8").splitlines():
        if line.strip():
            k, _, v = line.partition("=")
            meta[k.strip()] = v.strip()
    start = (end // 4 + 1) * 4
    xres, yres = int(meta["XRes"]), int(meta["YRes"])
    data = np.frombuffer(blob, dtype="<f4", count=xres * yres, offset=start)
    return data.reshape(yres, xres), meta
