"""AFM image colour maps, one module for every picture AFMTune makes: the dashboard's live
image and 3-D surface, the server's PNG of a frame, the CLI's reproduction images (Figs. 5–6);
and what their annotations share: the scale bar's 1-2-5 length and its label, and the font.

The tables are matplotlib's (a dependency of python-control, hence of afmcore): "afmhot"
(black → red → yellow → white, r = 2t, g = 2t − ½, b = 2t − 1), "viridis", "gray" and the
diverging "coolwarm" for error maps. Only the 256-entry lookup tables are used; no figure is
drawn. Numbers are mapped linearly from [lo, hi]; NaN (not scanned) gets its own colour.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from afmcore.errors import ParameterError

__all__ = [
    "COLORMAPS",
    "NAN_RGB",
    "colorbar",
    "label_font",
    "length_text",
    "lut",
    "nice_length_um",
    "to_rgb",
    "value_range",
]

COLORMAPS = ("afmhot", "viridis", "gray", "coolwarm")
#: colour of pixels without a value (lines not yet scanned)
NAN_RGB = (40, 44, 52)
_LUTS: dict[str, np.ndarray] = {}


def lut(name: str = "afmhot") -> np.ndarray:
    """(256, 3) uint8 lookup table of the colour map ``name``."""
    if name not in COLORMAPS:
        raise ParameterError("colormap", f"expected one of {COLORMAPS}, got {name!r}")
    if name not in _LUTS:
        from matplotlib import colormaps

        rgba = colormaps[name](np.linspace(0.0, 1.0, 256), bytes=True)
        _LUTS[name] = np.ascontiguousarray(rgba[:, :3], dtype=np.uint8)
    return _LUTS[name]


def value_range(z: np.ndarray, symmetric: bool = False) -> tuple[float, float]:
    """(lo, hi) of the finite values, robust to a few outliers (0.5 / 99.5 percentiles)."""
    z = np.asarray(z, dtype=float)
    finite = z[np.isfinite(z)]
    if finite.size == 0:
        return (-1.0, 1.0)
    lo, hi = np.percentile(finite, [0.5, 99.5])
    if symmetric:
        r = max(abs(lo), abs(hi))
        lo, hi = -r, r
    if not hi > lo:
        lo, hi = lo - 0.5, hi + 0.5
    return float(lo), float(hi)


def to_rgb(
    z: np.ndarray,
    lo: float | None = None,
    hi: float | None = None,
    name: str = "afmhot",
    nan_rgb: tuple[int, int, int] = NAN_RGB,
    scale: int = 1,
) -> np.ndarray:
    """Colour-map a 2-D array to (H, W, 3) uint8, linearly from [lo, hi] (default: the
    robust :func:`value_range`); NaN pixels get ``nan_rgb``; ``scale`` > 1 enlarges by
    pixel repetition."""
    z = np.asarray(z, dtype=float)
    if lo is None or hi is None:
        rlo, rhi = value_range(z)
        lo = rlo if lo is None else lo
        hi = rhi if hi is None else hi
    span = hi - lo if hi > lo else 1.0
    t = (z - lo) / span
    mask = ~np.isfinite(t)
    idx = np.clip(np.rint(np.nan_to_num(t, nan=0.0) * 255.0), 0, 255).astype(np.intp)
    rgb = lut(name)[idx]
    if mask.any():
        rgb[mask] = nan_rgb
    if scale > 1:
        rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    return rgb


def colorbar(height: int, width: int = 16, name: str = "afmhot") -> np.ndarray:
    """A vertical colour bar (H, W, 3), high values at the top."""
    t = np.linspace(1.0, 0.0, max(2, height))[:, None]
    return to_rgb(np.repeat(t, width, axis=1), 0.0, 1.0, name)


# --- annotations: the scale bar and its text -------------------------------------------------


def nice_length_um(size_um: float, fraction: float = 0.25, slack: float = 1.0) -> float:
    """The largest 1-2-5 length (µm: 1, 2, 5 or 10 × a power of ten) not above
    ``slack`` × ``fraction`` of ``size_um`` (for a scale bar)."""
    target = max(float(size_um) * fraction, 1e-9)
    e = math.floor(math.log10(target))
    best = 10.0**e
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10.0**e <= target * slack * (1 + 1e-9):
            best = m * 10.0**e
    return best


def length_text(um: float) -> str:
    """A scale-bar label: "0.5 µm", or "200 nm" below 1 µm."""
    return f"{um:g} µm" if um >= 1 else f"{um * 1000:g} nm"


@lru_cache(maxsize=8)
def label_font(size: int):
    """A Pillow font of ``size`` px for image labels: DejaVu Sans (or Liberation Sans) where
    installed, else Pillow's own default font."""
    from PIL import ImageFont

    for path in (
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
        "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf",
    ):
        try:
            return ImageFont.truetype(path, size)
        except OSError:
            continue
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()
