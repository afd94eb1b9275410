"""Binary little-endian and ASCII PLY, the common layouts of scanners' point clouds and meshes, read
(and binary written) without trimesh (whose import is ~0.3 s of a ``register`` run).

:func:`read_ply` handles a vertex element (any numeric ``x``, ``y``, ``z``, optional ``nx``, ``ny``,
``nz`` or ``normal_x``, ``normal_y``, ``normal_z``, other properties skipped) and an optional face element of triangles only (one list property).
Anything else (big-endian, polygons, other elements, a size that does not add up) returns None,
and the caller reads the file with trimesh as before, so odd and broken files behave as they did.
An ASCII file's values are read as numbers (``nan`` and ``inf`` too, which the scan's checks then
refuse with their own message); a value that is not a number raises ValueError.
"""
from __future__ import annotations

import numpy as np

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
          "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
          "double": "f8", "float64": "f8"}
MAX_HEADER = 1 << 16  # bytes: a longer header is not one this reader handles


def _header(data: bytes):
    """The header's elements [(name, count, [(property, type) or (property, (count type, index type))])],
    the data's offset and whether it is ASCII; None if it is not a binary little-endian or ASCII PLY of
    known types."""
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
    if fmt not in (["binary_little_endian", "1.0"], ["ascii", "1.0"]):
        return None
    return elements, nl + 1, fmt[0] == "ascii"


def read_ply(path) -> tuple | None:
    """(points (N, 3) float64, normals (N, 3) float64 or None, faces (M, 3) int64 or None) of a binary
    little-endian or ASCII PLY point cloud or triangle mesh, or None where this reader does not handle the file
    (see the module's description). A mesh's vertex normals are not returned (as with trimesh's reader)."""
    with open(path, "rb") as f:
        data = f.read()
    head = _header(data)
    if head is None:
        return None
    elements, offset, ascii = head
    names = [e[0] for e in elements]
    if names not in (["vertex"], ["vertex", "face"]):
        return None
    _, n_v, props = elements[0]
    if any(isinstance(t, tuple) for _, t in props):
        return None
    fields = [p for p, _ in props]
    if not {"x", "y", "z"} <= set(fields) or len(set(fields)) != len(fields):
        return None
    if len(elements) == 2 and (len(elements[1][2]) != 1 or not isinstance(elements[1][2][0][1], tuple)):
        return None  # a face element other than one list of vertex indices
    if ascii:
        return _read_ascii(data[offset:], elements, fields)
    vtype = np.dtype([(p, "<" + t) for p, t in props])
    end = offset + n_v * vtype.itemsize
    faces = None
    if len(elements) == 2:
        _, n_f, fprops = elements[1]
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
    return points, _normals(faces, fields, lambda p: v[p]), faces


NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))  # the usual names, and PCL's


def _normals(faces, fields, column):
    """A point cloud's normals (N, 3) float64 from its ``nx``, ``ny``, ``nz`` (or ``normal_x`` ...) columns (``column``: name
    -> (N,)), or None (a mesh, or no normals)."""
    names = next((n for n in NORMAL_NAMES if set(n) <= set(fields)), None)
    if faces is not None or names is None:
        return None
    return np.stack([column(n) for n in names], axis=1).astype(np.float64)


def _read_ascii(body: bytes, elements, fields) -> tuple | None:
    """:func:`read_ply` on the data of an ASCII PLY (``body``: the bytes after the header): every value a
    whitespace-separated token, a vertex's in ``fields`` order, a face as its count (3) and three indices."""
    n_v, n_f = elements[0][1], elements[1][1] if len(elements) == 2 else 0
    tokens = body.split()
    k = n_v * len(fields)
    if len(elements) == 1 and len(tokens) != k:  # a cloud: truncated, a short row or extra data
        raise ValueError(f"{len(tokens)} values where its header promises {k} ({n_v} vertices of {len(fields)}): truncated or malformed")
    if len(tokens) != k + 4 * n_f:  # truncated, extra data, or polygons other than triangles
        return None
    try:
        v = np.array(tokens[:k]).astype(np.float64).reshape(n_v, len(fields))
    except ValueError:
        raise ValueError("a vertex value is not a number") from None
    faces = None
    if len(elements) == 2:
        try:
            rec = np.array(tokens[k:]).astype(np.int64).reshape(n_f, 4) if n_f else np.zeros((0, 4), np.int64)
        except ValueError:
            raise ValueError("a face index is not a whole number") from None
        if not (rec[:, 0] == 3).all():
            return None
        faces = rec[:, 1:] if n_f else None
    col = {p: v[:, j] for j, p in enumerate(fields)}
    points = np.stack([col["x"], col["y"], col["z"]], axis=1)
    return points, _normals(faces, fields, col.__getitem__), faces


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
