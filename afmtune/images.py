"""Image files written by the CLI (the edge where Pillow is used; afmcore makes arrays)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_png"]


def write_png(path, rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) or (H, W) uint8 array as PNG with Pillow."""
    try:
        from PIL import Image
    except ImportError as exc:  # Pillow comes with the server/ui extras
        raise SystemExit(
            "afmtune: writing PNG images needs Pillow (pip install 'afmtune[server]')"
        ) from exc
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError("rgb: expected a uint8 (H, W) or (H, W, 3) array")
    p = Path(path)
    Image.fromarray(a).save(p, format="PNG")
    return p
