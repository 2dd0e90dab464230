"""A dependency-free PNG writer (zlib only) and an AFM-style colour map.

Pillow is an optional dependency of AFMTune; afmcore must not need it.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["encode_png", "write_png", "afmhot", "to_rgb"]


def _chunk(tag: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + tag
        + data
        + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
    )


def encode_png(pixels: np.ndarray) -> bytes:
    """PNG bytes of an 8-bit grey (H, W) or RGB (H, W, 3) array."""
    a = np.asarray(pixels)
    if a.dtype != np.uint8:
        raise ValueError("pixels: expected uint8")
    if a.ndim == 2:
        color, a3 = 0, a[:, :, None]
    elif a.ndim == 3 and a.shape[2] == 3:
        color, a3 = 2, a
    else:
        raise ValueError("pixels: expected (H, W) or (H, W, 3)")
    h, w, c = a3.shape
    raw = np.zeros((h, 1 + w * c), np.uint8)  # filter type 0 per scanline
    raw[:, 1:] = a3.reshape(h, w * c)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
        + _chunk(b"IEND", b"")
    )


def write_png(path, pixels: np.ndarray) -> Path:
    p = Path(path)
    p.write_bytes(encode_png(pixels))
    return p


def afmhot(t: np.ndarray) -> np.ndarray:
    """The 'afmhot' colour map: t in [0, 1] → RGB uint8 (black → red → yellow → white)."""
    t = np.clip(np.nan_to_num(np.asarray(t, float), nan=0.0), 0.0, 1.0)
    rgb = np.stack([2 * t, 2 * t - 0.5, 2 * t - 1.0], axis=-1)
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def to_rgb(image: np.ndarray, lo: float, hi: float, scale: int = 1) -> np.ndarray:
    """Map ``image`` linearly from [lo, hi] through :func:`afmhot`; NaN rows are black.
    ``scale`` > 1 enlarges by pixel repetition."""
    span = hi - lo if hi > lo else 1.0
    rgb = afmhot((np.asarray(image, float) - lo) / span)
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    return rgb
