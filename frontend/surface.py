"""The topography as a 3-D colour-mapped height surface (trimesh with per-vertex colours)."""

from __future__ import annotations

import numpy as np

from afmcore.colormap import to_rgb, value_range

__all__ = ["downsample", "surface_geometry"]


def downsample(z: np.ndarray, max_side: int = 96) -> np.ndarray:
    """Block-average ``z`` so that neither side exceeds ``max_side`` (NaN-aware)."""
    z = np.asarray(z, dtype=float)
    h, w = z.shape
    f = int(np.ceil(max(h, w) / max_side))
    if f <= 1:
        return z
    hh, ww = (h // f) * f, (w // f) * f
    blocks = z[:hh, :ww].reshape(hh // f, f, ww // f, f)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(blocks)
        s = np.where(finite, blocks, 0.0).sum(axis=(1, 3))
        n = finite.sum(axis=(1, 3))
        out = np.where(n > 0, s / np.maximum(n, 1), np.nan)
    return out


def surface_geometry(
    z: np.ndarray,
    size_um: float,
    relief_fraction: float = 0.15,
    colormap: str = "afmhot",
    max_side: int = 96,
    lo: float | None = None,
    hi: float | None = None,
):
    """Vertices (N, 3) float32, faces (M, 3) uint32 and vertex colours (N, 3) uint8.

    x and y span ``size_um`` (centred, y growing with the line index as in Fig. 1b); the
    height is scaled so its range is ``relief_fraction`` of the scan size (the deflection
    has no µm scale of its own). Only rows already scanned are meshed (the surface grows
    line by line from the top edge, as the frame does).
    """
    zd = downsample(z, max_side)
    full_rows, cols = zd.shape
    scanned = np.flatnonzero(np.isfinite(zd).any(axis=1))
    if scanned.size < 2 or cols < 2:
        raise ValueError("surface: need at least 2×2 scanned samples")
    first, last = int(scanned[0]), int(scanned[-1])
    zd = zd[first : last + 1]
    rows = zd.shape[0]
    rlo, rhi = value_range(zd)
    lo = rlo if lo is None else lo
    hi = rhi if hi is None else hi
    span = hi - lo if hi > lo else 1.0
    zn = np.nan_to_num((zd - lo) / span, nan=0.0).clip(0.0, 1.0)
    xs = np.linspace(-size_um / 2, size_um / 2, cols)
    ys_all = np.linspace(size_um / 2, -size_um / 2, full_rows)  # first line at the top (−a, b)
    ys = ys_all[first : last + 1]
    xx, yy = np.meshgrid(xs, ys)
    zz = zn * relief_fraction * size_um
    vertices = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3).astype(np.float32)
    idx = np.arange(rows * cols, dtype=np.uint32).reshape(rows, cols)
    a = idx[:-1, :-1].ravel()
    b = idx[:-1, 1:].ravel()
    c = idx[1:, :-1].ravel()
    d = idx[1:, 1:].ravel()
    # counter-clockwise seen from +z (normals up)
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.uint32)
    colors = to_rgb(zd, lo, hi, colormap).reshape(-1, 3)
    return vertices, faces, colors
