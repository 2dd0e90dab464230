"""The unlit GLB of the 3-D surface (frontend.glb): a valid glTF 2.0 binary that an
independent reader (trimesh) loads back to the same mesh, with linear vertex colours."""

from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest

from frontend.glb import srgb_to_linear, unlit_mesh_glb
from frontend.surface import surface_geometry


def _chunks(glb: bytes) -> tuple[dict, bytes]:
    magic, version, total = struct.unpack_from("<4sII", glb, 0)
    assert (magic, version, total) == (b"glTF", 2, len(glb))
    n_json, t_json = struct.unpack_from("<I4s", glb, 12)
    assert t_json == b"JSON" and n_json % 4 == 0
    doc = json.loads(glb[20 : 20 + n_json])
    n_bin, t_bin = struct.unpack_from("<I4s", glb, 20 + n_json)
    assert t_bin == b"BIN\0" and n_bin % 4 == 0
    return doc, glb[28 + n_json : 28 + n_json + n_bin]


def test_surface_glb_round_trips_through_trimesh():
    trimesh = pytest.importorskip("trimesh")
    z = np.add.outer(np.linspace(0, 1, 20), np.linspace(0, 2, 24))
    v, f, c = surface_geometry(z, 2.4, max_side=32)
    glb = unlit_mesh_glb(v, f, c)
    doc, blob = _chunks(glb)
    mat = doc["materials"][0]
    assert "KHR_materials_unlit" in mat["extensions"]
    assert doc["extensionsUsed"] == ["KHR_materials_unlit"]
    pos = doc["accessors"][0]
    assert pos["count"] == len(v)
    assert np.allclose(pos["min"], v.min(axis=0)) and np.allclose(pos["max"], v.max(axis=0))
    for view in doc["bufferViews"]:
        assert view["byteOffset"] % 4 == 0
    # the colours are stored linear: the sRGB decoding of the colour map's bytes
    cv = doc["bufferViews"][1]
    stored = np.frombuffer(blob, np.float32, len(v) * 3, cv["byteOffset"]).reshape(-1, 3)
    assert np.allclose(stored, srgb_to_linear(c), atol=1e-6)
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    mesh = next(iter(scene.geometry.values())) if hasattr(scene, "geometry") else scene
    assert np.allclose(mesh.vertices, v, atol=1e-6)
    assert np.array_equal(np.asarray(mesh.faces), f.astype(np.int64))


def test_srgb_decoding_known_values():
    # IEC 61966-2-1: 0 → 0, 255 → 1, 10/255 on the linear segment, 128/255 → 0.2158605
    out = srgb_to_linear(np.array([0, 10, 128, 255]))
    assert out[0] == 0.0 and out[3] == pytest.approx(1.0)
    assert out[1] == pytest.approx(10 / 255 / 12.92)
    assert out[2] == pytest.approx(0.2158605, abs=1e-6)


@pytest.mark.parametrize(
    ("vertices", "faces", "colors", "field"),
    [
        ([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]], [[0, 1, 2]], np.zeros((3, 3)), "vertices"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, np.inf]], [[0, 1, 2]], np.zeros((3, 3)), "vertices"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 3]], np.zeros((3, 3)), "faces"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], np.zeros((2, 3)), "colors_u8"),
    ],
)
def test_bad_mesh_is_refused_naming_the_argument(vertices, faces, colors, field):
    with pytest.raises(ValueError, match=field):
        unlit_mesh_glb(np.array(vertices, float), np.array(faces), colors)
