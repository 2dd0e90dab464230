"""Colour maps for AFM images (numpy only): normalisation (Eq. 13) and RGB lookup tables."""

from __future__ import annotations

import numpy as np

__all__ = [
    "COLORMAPS",
    "lut",
    "normalize_deflection",
    "to_rgb",
    "colorbar",
    "value_range",
]

# Anchor points (position, r, g, b), linearly interpolated to 256 entries.
_ANCHORS: dict[str, list[tuple[float, int, int, int]]] = {
    # Gwyddion's / AFM "gold" look: black → brown → gold → white
    "afmhot": [
        (0.0, 0, 0, 0),
        (0.25, 128, 0, 0),
        (0.5, 255, 128, 0),
        (0.75, 255, 255, 128),
        (1.0, 255, 255, 255),
    ],
    "viridis": [
        (0.0, 68, 1, 84),
        (0.125, 71, 44, 122),
        (0.25, 59, 81, 139),
        (0.375, 44, 113, 142),
        (0.5, 33, 144, 141),
        (0.625, 39, 173, 129),
        (0.75, 92, 200, 99),
        (0.875, 170, 220, 50),
        (1.0, 253, 231, 37),
    ],
    "gray": [(0.0, 0, 0, 0), (1.0, 255, 255, 255)],
    # diverging, for error maps: blue → white → red
    "coolwarm": [
        (0.0, 59, 76, 192),
        (0.5, 221, 221, 221),
        (1.0, 180, 4, 38),
    ],
}

COLORMAPS = tuple(_ANCHORS)
_LUTS: dict[str, np.ndarray] = {}


def lut(name: str = "afmhot") -> np.ndarray:
    """(256, 3) uint8 lookup table of the colour map ``name``."""
    if name not in _ANCHORS:
        raise ValueError(f"colormap: expected one of {COLORMAPS}, got {name!r}")
    if name not in _LUTS:
        a = np.asarray(_ANCHORS[name], dtype=float)
        x = np.linspace(0.0, 1.0, 256)
        table = np.stack([np.interp(x, a[:, 0], a[:, i]) for i in (1, 2, 3)], axis=1)
        _LUTS[name] = np.clip(np.round(table), 0, 255).astype(np.uint8)
    return _LUTS[name]


def normalize_deflection(v: np.ndarray, mean: float | None = None, peak: float | None = None):
    """V̂ = (V − V̄)/max|V| (Eq. 13), NaN (not yet scanned) kept as NaN.

    ``mean`` and ``peak`` default to the finite values of ``v``; pass common values to
    put several images on one z-scale, as the paper does for Figs. 5 and 6.
    """
    v = np.asarray(v, dtype=float)
    finite = v[np.isfinite(v)]
    if finite.size == 0:
        return np.full(v.shape, np.nan)
    m = float(np.mean(finite)) if mean is None else float(mean)
    p = float(np.max(np.abs(finite))) if peak is None else float(peak)
    if not np.isfinite(p) or p <= 0:
        p = 1.0
    return (v - m) / p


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
    nan_rgb: tuple[int, int, int] = (40, 44, 52),
) -> np.ndarray:
    """Colour-map a 2-D array to (H, W, 3) uint8; NaN pixels get ``nan_rgb``."""
    z = np.asarray(z, dtype=float)
    if lo is None or hi is None:
        rlo, rhi = value_range(z)
        lo = rlo if lo is None else lo
        hi = rhi if hi is None else hi
    span = hi - lo if hi > lo else 1.0
    t = (z - lo) / span
    mask = ~np.isfinite(t)
    idx = np.clip(np.nan_to_num(t, nan=0.0) * 255.0, 0, 255).astype(np.intp)
    rgb = lut(name)[idx]
    if mask.any():
        rgb[mask] = nan_rgb
    return rgb


def colorbar(height: int, width: int = 16, name: str = "afmhot") -> np.ndarray:
    """A vertical colour bar (H, W, 3), high values at the top."""
    t = np.linspace(1.0, 0.0, max(2, height))[:, None]
    return to_rgb(np.repeat(t, width, axis=1), 0.0, 1.0, name)
