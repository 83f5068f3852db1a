"""Point clouds and meshes on disk (PLY), the one place that reads and writes them.

A ``PointCloud`` is positions (N×3 float64, scene units) with optional per-point colours (uint8
RGB), normals (unit vectors) and named scalar fields (float32, or unsigned integers: a count), written
as binary little-endian PLY.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recon import ReconError
from recon.io.atomic import write_bytes


@dataclass
class PointCloud:
    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    scalars: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)


_SCALAR_TYPES = {"|u1": "|u1", "<u2": "<u2", "<u4": "<u4"}  # integer scalars keep their type; others: float


def write_ply(path: Path, cloud: PointCloud) -> None:
    n = len(cloud.points)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if cloud.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if cloud.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fields += [(name, _SCALAR_TYPES.get(np.asarray(values).dtype.str, "<f4")) for name, values in cloud.scalars.items()]
    rows = np.empty(n, dtype=fields)
    for i, axis in enumerate("xyz"):
        rows[axis] = cloud.points[:, i]
    if cloud.normals is not None:
        for i, axis in enumerate(("nx", "ny", "nz")):
            rows[axis] = cloud.normals[:, i]
    if cloud.colors is not None:
        for i, channel in enumerate(("red", "green", "blue")):
            rows[channel] = cloud.colors[:, i]
    for name, values in cloud.scalars.items():
        rows[name] = values
    ply_type = {"<f4": "float", "u1": "uchar", "|u1": "uchar", "<u2": "ushort", "<u4": "uint"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {ply_type[t]} {name}" for name, t in fields]
    header += ["end_header", ""]
    write_bytes(Path(path), ["\n".join(header).encode(), rows],
                check=lambda tmp: _check_ply(tmp, {"vertex": n}, n * rows.dtype.itemsize))


def _header(path: Path) -> tuple[list[str], int] | None:
    """The lines of a PLY file's header after ``ply`` and the header's length in bytes; None if the file
    does not start with a PLY header."""
    with open(path, "rb") as handle:
        head = handle.read(1 << 16)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        return None
    return head[:end].decode("ascii", "replace").splitlines()[1:], end + len(b"end_header\n")


def ply_header(path: Path) -> tuple[dict[str, int], int]:
    """Element counts of a PLY file's header and the header's length in bytes."""
    header = _header(path)
    if header is None:
        raise ReconError(f"{path}: not a PLY file (no header)")
    counts = {}
    for line in header[0]:
        parts = line.split()
        if len(parts) == 3 and parts[0] == "element":
            counts[parts[1]] = int(parts[2])
    return counts, header[1]


def _check_ply(path: Path, counts: dict[str, int], body_bytes: int | None = None) -> None:
    """Refuse a written PLY whose header does not give ``counts`` or whose size is not the header and
    ``body_bytes`` (a short write)."""
    found, header_bytes = ply_header(path)
    if any(found.get(k) != v for k, v in counts.items()):
        raise OSError(f"{path}: the PLY written reads back as {found}, not {counts}")
    if body_bytes is not None and Path(path).stat().st_size != header_bytes + body_bytes:
        raise OSError(f"{path}: the PLY written is {Path(path).stat().st_size} bytes, not "
                      f"{header_bytes + body_bytes}")


def _check_glb(path: Path) -> None:
    with open(path, "rb") as handle:
        head = handle.read(12)
    if len(head) < 12 or head[:4] != b"glTF" or int.from_bytes(head[8:12], "little") != Path(path).stat().st_size:
        raise OSError(f"{path}: the GLB written does not read back whole")


_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1", "uint8": "u1",
              "char": "i1", "int8": "i1", "ushort": "<u2", "uint16": "<u2", "short": "<i2", "int16": "<i2",
              "uint": "<u4", "uint32": "<u4", "int": "<i4", "int32": "<i4"}


def _binary_vertex_ply(path: Path) -> PointCloud | None:
    """A binary little-endian PLY holding only vertices with scalar properties (as ``write_ply`` writes
    them), read in one pass with NumPy: points (float64), colours, normals and other properties as
    scalars; None for any other file."""
    header = _header(path)
    if header is None:
        return None
    lines, body = header
    if not lines or lines[0].split()[:2] != ["format", "binary_little_endian"]:
        return None
    count, fields = None, []
    for line in lines[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "element":
            if count is not None or parts[1] != "vertex":
                return None  # faces or other elements: not a plain cloud
            count = int(parts[2])
        elif parts[0] == "property" and len(parts) == 3 and parts[1] in _PLY_TYPES:
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
        else:
            return None  # list properties
    names = [name for name, _ in fields]
    if count is None or not {"x", "y", "z"} <= set(names):
        return None
    dtype = np.dtype(fields)
    if count == 0:
        raise ReconError(f"{path}: holds no points")
    if Path(path).stat().st_size < body + count * dtype.itemsize:
        raise ReconError(f"{path}: truncated (the header promises {count} points)")
    rows = np.fromfile(path, dtype=dtype, count=count, offset=body)
    points = np.stack([rows[a].astype(np.float64) for a in "xyz"], axis=1)
    colors = np.stack([rows[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8) \
        if {"red", "green", "blue"} <= set(names) else None
    normals = np.stack([rows[a] for a in ("nx", "ny", "nz")], axis=1).astype(np.float32) \
        if {"nx", "ny", "nz"} <= set(names) else None
    taken = {"x", "y", "z", "red", "green", "blue", "alpha", "nx", "ny", "nz"}
    return PointCloud(points, colors, normals, {n: rows[n].copy() for n in names if n not in taken})


def read_point_cloud(path: Path, mesh_samples: int = 0) -> PointCloud:
    """Vertices of a PLY/OBJ/STL/GLB file; a file with faces is sampled uniformly on its surface
    instead when ``mesh_samples`` > 0 (colours and normals dropped). A binary cloud as ``write_ply``
    writes it comes back whole (normals and scalars too), read without trimesh."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: no such point cloud or mesh file")
    if path.suffix.lower() == ".ply":
        cloud = _binary_vertex_ply(path)
        if cloud is not None:
            return cloud
    try:
        geom = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise ReconError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from None
    if isinstance(geom, trimesh.Scene):
        geom = geom.to_geometry() if hasattr(geom, "to_geometry") else geom.dump(concatenate=True)
    if isinstance(geom, trimesh.Trimesh) and len(geom.faces) and mesh_samples > 0:
        pts, _ = trimesh.sample.sample_surface_even(geom, mesh_samples, seed=0)
        return PointCloud(np.asarray(pts, np.float64))
    vertices = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), np.float64)
    if len(vertices) == 0:
        raise ReconError(f"{path}: holds no points")
    colors = None
    visual_colors = getattr(geom, "colors", None)
    if visual_colors is None and hasattr(geom, "visual"):
        visual_colors = getattr(geom.visual, "vertex_colors", None)
    if visual_colors is not None and len(visual_colors) == len(vertices):
        colors = np.asarray(visual_colors)[:, :3].astype(np.uint8)
    return PointCloud(vertices, colors)


def read_mesh(path: Path):
    """A triangle mesh (trimesh.Trimesh); a clear error when the file has no faces."""
    import trimesh

    path = Path(path)
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:
        raise ReconError(f"{path}: cannot read a mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ReconError(f"{path}: holds no triangles")
    return mesh


def unit_normals(normals: np.ndarray) -> np.ndarray:
    """Vertex normals (unit, or zero at a vertex of no face or of degenerate faces only) with the zero ones
    set to +z: glTF wants unit normals everywhere."""
    normals = np.array(normals, np.float64)
    normals[np.linalg.norm(normals, axis=1) < 0.5] = (0.0, 0.0, 1.0)
    return normals


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """PLY, OBJ or GLB by the suffix, atomically, with unit vertex normals (area-weighted face normals;
    +z at a vertex without a proper face)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colors, process=False)
    mesh.vertex_normals = unit_normals(mesh.vertex_normals)  # set now, so that every exporter writes them
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in ("ply", "obj", "glb"):
        raise ReconError(f"{path}: mesh format .{suffix} not supported (ply, obj, glb)")
    data = mesh.export(file_type=suffix)
    check = {"ply": lambda tmp: _check_ply(tmp, {"vertex": len(vertices), "face": len(faces)}),
             "glb": _check_glb, "obj": None}[suffix]
    write_bytes(Path(path), data.encode() if isinstance(data, str) else data, check=check)
