"""A coloured triangle mesh as a binary glTF 2.0 file (GLB) with an *unlit* material.

The 3-D surface of the Image section is a height mesh with a colour per vertex (the colour
map of the 2-D image). viser's ``add_mesh_trimesh`` exports it with trimesh's default PBR
material, which three.js draws with ``MeshStandardMaterial`` (a lit, physically based
shader). In a browser without a GPU (headless Chromium, remote desktops: SwiftShader) each
frame of that surface took the page's main thread 90–430 ms (``bench/ui_profile.py``), and
viser renders the scene at least once a second, so a slider move often waited behind it.

The material here carries the ``KHR_materials_unlit`` extension (glTF's own, which
three.js' ``GLTFLoader`` maps to ``MeshBasicMaterial``): no lighting, each vertex shows its
colour exactly, so the surface's colours are the colour map's — the height is in the
geometry and in the colours. The vertex colours are stored linear, as glTF requires
(sRGB-decoded from the colour map's 8-bit values), so that the browser, which encodes its
output as sRGB, shows the colour map's own colours.

Layout (glTF 2.0, §4.4 "GLB File Format Specification"): a 12-byte header (magic ``glTF``,
version 2, total length), a JSON chunk padded with spaces to 4 bytes, a BIN chunk padded
with zeros; every accessor's data starts on a 4-byte boundary.
"""

from __future__ import annotations

import json
import struct

import numpy as np

__all__ = ["srgb_to_linear", "unlit_mesh_glb"]

_FLOAT = 5126  # glTF componentType FLOAT
_UINT = 5125  # UNSIGNED_INT
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_TRIANGLES = 4


def srgb_to_linear(rgb_u8: np.ndarray) -> np.ndarray:
    """8-bit sRGB values → linear floats in [0, 1] (the sRGB standard's decoding curve)."""
    c = np.asarray(rgb_u8, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _pad(b: bytes, fill: bytes) -> bytes:
    return b + fill * (-len(b) % 4)


def unlit_mesh_glb(vertices: np.ndarray, faces: np.ndarray, colors_u8: np.ndarray) -> bytes:
    """GLB bytes of one mesh: ``vertices`` (N, 3), ``faces`` (M, 3) vertex indices and
    ``colors_u8`` (N, 3) 8-bit sRGB colours, drawn unlit and from both sides.

    Raises ValueError naming the argument when a shape is wrong, an index is out of range
    or a vertex is not finite."""
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces)
    c = np.asarray(colors_u8)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ValueError(f"vertices: need shape (N ≥ 3, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices: NaN or infinite coordinates")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise ValueError(f"faces: need shape (M ≥ 1, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces: indices must be integers in [0, {len(v) - 1}]")
    if c.shape != v.shape:
        raise ValueError(f"colors_u8: need shape {v.shape} (one RGB per vertex), got {c.shape}")
    pos = v.tobytes()
    col = srgb_to_linear(c).astype(np.float32).tobytes()
    idx = f.astype(np.uint32).tobytes()
    views, blob = [], b""
    for data, target in ((pos, _ARRAY_BUFFER), (col, _ARRAY_BUFFER), (idx, _ELEMENT_ARRAY_BUFFER)):
        views.append(
            {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), "target": target}
        )
        blob = _pad(blob + data, b"\0")
    doc = {
        "asset": {"version": "2.0", "generator": "afmtune frontend.glb"},
        "extensionsUsed": ["KHR_materials_unlit"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0}],
        "meshes": [
            {
                "primitives": [
                    {
                        "attributes": {"POSITION": 0, "COLOR_0": 1},
                        "indices": 2,
                        "material": 0,
                        "mode": _TRIANGLES,
                    }
                ]
            }
        ],
        "materials": [
            {
                "pbrMetallicRoughness": {
                    "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 1.0,
                },
                "extensions": {"KHR_materials_unlit": {}},
                "doubleSided": True,
            }
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": _FLOAT,
                "count": len(v),
                "type": "VEC3",
                "min": v.min(axis=0).tolist(),
                "max": v.max(axis=0).tolist(),
            },
            {"bufferView": 1, "componentType": _FLOAT, "count": len(v), "type": "VEC3"},
            {"bufferView": 2, "componentType": _UINT, "count": int(f.size), "type": "SCALAR"},
        ],
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    js = _pad(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    total = 12 + 8 + len(js) + 8 + len(blob)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<I4s", len(js), b"JSON"),
            js,
            struct.pack("<I4s", len(blob), b"BIN\0"),
            blob,
        ]
    )
