"""Binary little-endian PLY, the common layout of scanners' point clouds and meshes, read and written
without trimesh (whose import is ~0.3 s of a ``register`` run).

:func:`read_ply` handles a vertex element (any numeric ``x``, ``y``, ``z``, optional ``nx``, ``ny``,
``nz``, other properties skipped) and an optional face element of triangles only (one list property).
Anything else (ASCII, big-endian, polygons, other elements, a size that does not add up) returns None,
and the caller reads the file with trimesh as before, so odd and broken files behave as they did.
"""
from __future__ import annotations

import numpy as np

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
          "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
          "double": "f8", "float64": "f8"}
MAX_HEADER = 1 << 16  # bytes: a longer header is not one this reader handles


def _header(data: bytes):
    """The header's elements [(name, count, [(property, type) or (property, (count type, index type))])] and
    the data's offset; None if it is not a binary little-endian PLY of known types."""
    end = data.find(b"end_header", 0, MAX_HEADER)
    if not data.startswith(b"ply") or end < 0:
        return None
    nl = data.find(b"\n", end)
    if nl < 0:
        return None
    lines = data[:end].decode("ascii", "replace").splitlines()
    elements, fmt = [], None
    for line in lines[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format":
            fmt = w[1:]
        elif w[0] == "element" and len(w) == 3 and w[2].isdigit():
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in _TYPES:
            elements[-1][2].append((w[2], _TYPES[w[1]]))
        elif w[0] == "property" and elements and len(w) == 5 and w[1] == "list" and w[2] in _TYPES and w[3] in _TYPES:
            elements[-1][2].append((w[4], (_TYPES[w[2]], _TYPES[w[3]])))
        else:
            return None
    if fmt != ["binary_little_endian", "1.0"]:
        return None
    return elements, nl + 1


def read_ply(path) -> tuple | None:
    """(points (N, 3) float64, normals (N, 3) float64 or None, faces (M, 3) int64 or None) of a binary
    little-endian PLY point cloud or triangle mesh, or None where this reader does not handle the file
    (see the module's description). A mesh's vertex normals are not returned (as with trimesh's reader)."""
    with open(path, "rb") as f:
        data = f.read()
    head = _header(data)
    if head is None:
        return None
    elements, offset = head
    names = [e[0] for e in elements]
    if names not in (["vertex"], ["vertex", "face"]):
        return None
    _, n_v, props = elements[0]
    if any(isinstance(t, tuple) for _, t in props):
        return None
    fields = [p for p, _ in props]
    if not {"x", "y", "z"} <= set(fields) or len(set(fields)) != len(fields):
        return None
    vtype = np.dtype([(p, "<" + t) for p, t in props])
    end = offset + n_v * vtype.itemsize
    faces = None
    if len(elements) == 2:
        _, n_f, fprops = elements[1]
        if len(fprops) != 1 or not isinstance(fprops[0][1], tuple):
            return None
        count_t, index_t = fprops[0][1]
        ftype = np.dtype([("n", "<" + count_t), ("i", "<" + index_t, 3)])
        if len(data) != end + n_f * ftype.itemsize:
            return None
        rec = np.frombuffer(data, ftype, n_f, end)
        if n_f and not (rec["n"] == 3).all():  # polygons other than triangles, or a different layout
            return None
        faces = rec["i"].astype(np.int64) if n_f else None
    elif len(data) != end:
        return None
    v = np.frombuffer(data, vtype, n_v, offset)
    points = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    normals = None
    if faces is None and {"nx", "ny", "nz"} <= set(fields):
        normals = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(np.float64)
    return points, normals, faces


def write_ply(path, vertices: np.ndarray, faces: np.ndarray | None = None, normals: np.ndarray | None = None) -> None:
    """Binary little-endian PLY: vertices (V, 3), with ``normals`` (V, 3) if given, as float32, and, if given, triangle
    ``faces`` (F, 3) (the layout trimesh writes)."""
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    v = vertices if normals is None else np.hstack([vertices, normals])
    header = "ply\nformat binary_little_endian 1.0\n" f"element vertex {len(v)}\n" + "".join(f"property float {p}\n" for p in props)
    if faces is not None:
        faces = np.asarray(faces)
        rec = np.empty(len(faces), np.dtype([("n", "u1"), ("i", "<i4", 3)]))
        rec["n"], rec["i"] = 3, faces
        header += f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
    with open(path, "wb") as fh:
        fh.write((header + "end_header\n").encode("ascii"))
        fh.write(np.ascontiguousarray(v, dtype="<f4").tobytes())
        if faces is not None:
            fh.write(rec.tobytes())
