"""One colour map module (afmcore.colormap) for the dashboard, the server's PNG and the
CLI's images; PNG encoded by Pillow at the edges (server, CLI)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from afmcore.colormap import NAN_RGB, lut, to_rgb
from afmtune.images import write_png
from server.routers._images import png_bytes


def test_afmhot_is_the_gnuplot_formula():
    # afmhot by definition: r = 2t, g = 2t − 1/2, b = 2t − 1, clipped to [0, 1]
    t = np.linspace(0.0, 1.0, 256)
    ref = np.clip(np.stack([2 * t, 2 * t - 0.5, 2 * t - 1.0], axis=1), 0, 1) * 255
    assert np.max(np.abs(lut("afmhot").astype(float) - ref)) <= 1.0
    with pytest.raises(ValueError, match="^colormap:"):
        lut("nope")


def test_to_rgb_maps_linearly_and_marks_nan():
    z = np.array([[0.0, 0.5, 1.0, np.nan]])
    rgb = to_rgb(z, 0.0, 1.0)
    assert tuple(rgb[0, 0]) == (0, 0, 0) and tuple(rgb[0, 2]) == (255, 255, 255)
    assert tuple(rgb[0, 1]) == tuple(lut("afmhot")[128])  # 0.5·255 = 127.5 → 128
    assert tuple(rgb[0, 3]) == NAN_RGB
    assert to_rgb(z, 0.0, 1.0, scale=3).shape == (3, 12, 3)


def test_server_png_is_the_dashboard_colour_map():
    rng = np.random.default_rng(0)
    img = rng.normal(size=(16, 24)).astype(np.float32)
    img[5] = np.nan
    data = png_bytes(img)
    decoded = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    assert decoded.shape == (16, 24, 3)
    assert (decoded == to_rgb(img)).all()  # lossless, and the same colours as the dashboard
    assert (decoded[5] == NAN_RGB).all()


def test_cli_png_writer_round_trips(tmp_path):
    rgb = to_rgb(np.linspace(0, 1, 40).reshape(5, 8), 0.0, 1.0)
    p = write_png(tmp_path / "x.png", rgb)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (np.asarray(Image.open(p)) == rgb).all()
    with pytest.raises(ValueError, match="^rgb:"):
        write_png(tmp_path / "y.png", np.zeros((2, 2)))
