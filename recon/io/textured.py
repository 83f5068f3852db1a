"""Textured meshes on disk: binary glTF (GLB) and Wavefront OBJ + MTL + atlas images, written atomically.

The mesh is vertices (n, 3), unit normals (n, 3), UVs (n, 2, OBJ's convention: origin at the bottom
left; glTF's origin is the top left, so v is flipped there), faces (F, 3) and the atlas each face
samples; atlases are encoded images (JPEG or PNG bytes), one material each.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from recon.io.atomic import write_bytes
from recon.io.ply import _check_glb

_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071


def image_mime(data: bytes) -> str:
    return "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"


def write_textured_glb(path: Path, vertices: np.ndarray, normals: np.ndarray, uv: np.ndarray, faces: np.ndarray,
                       face_atlas: np.ndarray, atlases: list[bytes]) -> None:
    """One primitive per atlas (its own vertices), each with a metallic-free PBR material."""
    chunks: list[bytes] = []
    views, accessors, primitives = [], [], []
    offset = 0

    def add_view(data: bytes, target: int | None) -> int:
        nonlocal offset
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), **({"target": target} if target
                                                                                        else {})})
        padded = data + b"\x00" * (-len(data) % 4)
        chunks.append(padded)
        offset += len(padded)
        return len(views) - 1

    def add_accessor(array: np.ndarray, kind: str, target: int, bounds: bool = False) -> int:
        component = _UINT if array.dtype == np.uint32 else _FLOAT
        entry = {"bufferView": add_view(array.tobytes(), target), "componentType": component,
                 "count": int(array.shape[0]), "type": kind}
        if bounds:
            entry["min"], entry["max"] = array.min(axis=0).tolist(), array.max(axis=0).tolist()
        accessors.append(entry)
        return len(accessors) - 1

    for page in range(len(atlases)):
        mine = faces[face_atlas == page]
        if len(mine) == 0:
            continue
        used, local = np.unique(mine.ravel(), return_inverse=True)
        attributes = {
            "POSITION": add_accessor(vertices[used].astype(np.float32), "VEC3", _ARRAY_BUFFER, bounds=True),
            "NORMAL": add_accessor(normals[used].astype(np.float32), "VEC3", _ARRAY_BUFFER),
            "TEXCOORD_0": add_accessor(np.c_[uv[used, 0], 1 - uv[used, 1]].astype(np.float32), "VEC2",
                                       _ARRAY_BUFFER),
        }
        indices = add_accessor(local.astype(np.uint32), "SCALAR", _ELEMENT_ARRAY_BUFFER)
        primitives.append({"attributes": attributes, "indices": indices, "material": page, "mode": 4})
    images = [{"bufferView": add_view(data, None), "mimeType": image_mime(data)} for data in atlases]
    gltf = {
        "asset": {"version": "2.0", "generator": "recon"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": primitives}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": i}, "metallicFactor": 0.0,
                                                "roughnessFactor": 1.0}} for i in range(len(atlases))],
        "textures": [{"sampler": 0, "source": i} for i in range(len(atlases))],
        "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR, "wrapS": _CLAMP_TO_EDGE,
                      "wrapT": _CLAMP_TO_EDGE}],
        "images": images,
        "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": offset}],
    }
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    body = b"".join(chunks)
    data = (struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(text) + 8 + len(body))
            + struct.pack("<I4s", len(text), b"JSON") + text + struct.pack("<I4s", len(body), b"BIN\x00") + body)
    write_bytes(Path(path), data, check=_check_glb)


def _rows(line: str, values: np.ndarray) -> str:
    """``line`` formatted with each row of ``values`` (one format call: 4× faster than a loop)."""
    return (line * len(values)) % tuple(values.ravel().tolist())


def write_textured_obj(path: Path, vertices: np.ndarray, normals: np.ndarray, uv: np.ndarray, faces: np.ndarray,
                       face_atlas: np.ndarray, atlases: list[bytes]) -> list[Path]:
    """``path`` (.obj), its .mtl beside it and the atlases as ``STEM_N.jpg|png``; returns the files."""
    path = Path(path)
    names = [f"{path.stem}_{i}.{'png' if image_mime(data) == 'image/png' else 'jpg'}" for i, data in enumerate(atlases)]
    mtl = "".join(f"newmtl atlas{i}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {name}\n\n"
                  for i, name in enumerate(names))
    lines = [f"mtllib {path.stem}.mtl\n", _rows("v %.6f %.6f %.6f\n", vertices), _rows("vt %.6f %.6f\n", uv),
             _rows("vn %.4f %.4f %.4f\n", normals)]
    for page in range(len(atlases)):
        mine = faces[face_atlas == page] + 1
        lines.append(f"usemtl atlas{page}\n")
        lines.append(_rows("f %d/%d/%d %d/%d/%d %d/%d/%d\n", np.repeat(mine, 3, axis=1)))
    written = []
    for name, data in zip(names, atlases):
        write_bytes(path.with_name(name), data)
        written.append(path.with_name(name))
    write_bytes(path.with_suffix(".mtl"), mtl.encode())
    write_bytes(path, "".join(lines).encode())
    return [path, path.with_suffix(".mtl"), *written]
