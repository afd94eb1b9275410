"""PCD, the Point Cloud Library's format (depth sensors through PCL and ROS), read without PCL.

:func:`read_pcd` handles ``DATA ascii``, ``binary`` (records point after point) and ``binary_compressed``
(LZF over the fields one after another), fields of any ``TYPE`` (F, I, U) and ``SIZE`` (1, 2, 4, 8) and
``COUNT`` (a histogram field of many values is skipped like any other). Points are ``x``, ``y``, ``z``;
normals ``normal_x``, ``normal_y``, ``normal_z`` where all three are present. An organised cloud
(``HEIGHT`` > 1, a depth image's pixels) holds NaN where the sensor saw nothing: those points are
dropped, as PCL's own ``removeNaNFromPointCloud`` does; normals are kept only if finite on every
point left. ``VIEWPOINT`` (the sensor's pose) is not used.
"""
from __future__ import annotations

import numpy as np

_KINDS = {"F": "f", "I": "i", "U": "u"}
MAX_HEADER_LINES = 64


def read_pcd(path) -> tuple:
    """(points (N, 3) float64, normals (N, 3) float64 or None) of a PCD file; ValueError with one line
    where the file is not one (the caller reports it as a read error)."""
    with open(path, "rb") as f:
        data = f.read()
    head, offset = _header(data)
    names, sizes, kinds, counts = head["FIELDS"], head["SIZE"], head["TYPE"], head["COUNT"]
    n = int(head["POINTS"][0]) if "POINTS" in head else int(head["WIDTH"][0]) * int(head["HEIGHT"][0])
    if not (len(names) == len(sizes) == len(kinds) == len(counts)):
        raise ValueError("FIELDS, SIZE, TYPE and COUNT differ in length")
    if not {"x", "y", "z"} <= set(names):
        raise ValueError(f"no x, y, z fields (FIELDS {' '.join(names)})")
    dtypes = []
    for s, k in zip(sizes, kinds):
        if k not in _KINDS or s not in ("1", "2", "4", "8") or (k == "F" and s not in ("4", "8")):
            raise ValueError(f"unsupported field type {k}{s}")
        dtypes.append(np.dtype("<" + _KINDS[k] + s))
    counts = [int(c) for c in counts]
    mode = head["DATA"][0].lower()
    if mode == "ascii":
        cols = _ascii(data[offset:], n, sum(counts))
        column = {}
        j = 0
        for name, c in zip(names, counts):
            column[name] = cols[:, j]
            j += c
    elif mode == "binary":
        rec = np.dtype([(f"f{i}", t, (c,)) for i, (t, c) in enumerate(zip(dtypes, counts))])
        if len(data) < offset + n * rec.itemsize:
            raise ValueError(f"truncated: {n} points need {n * rec.itemsize} bytes of data, the file has {len(data) - offset}")
        arr = np.frombuffer(data, rec, n, offset)
        column = {name: arr[f"f{i}"][:, 0].astype(np.float64) for i, name in enumerate(names)}
    elif mode == "binary_compressed":
        if len(data) < offset + 8:
            raise ValueError("truncated before the compressed data")
        packed, size = np.frombuffer(data, "<u4", 2, offset)
        raw = lzf_decompress(data[offset + 8:offset + 8 + int(packed)], int(size))
        column, at = {}, 0
        for name, t, c in zip(names, dtypes, counts):  # each field's values for every point, one field after another
            width = n * c * t.itemsize
            if at + width > len(raw):
                raise ValueError("the compressed data is shorter than its fields")
            column[name] = np.frombuffer(raw, t, n * c, at).reshape(n, c)[:, 0].astype(np.float64)
            at += width
    else:
        raise ValueError(f"unsupported DATA {mode}")
    points = np.stack([column["x"], column["y"], column["z"]], axis=1)
    normals = None
    if {"normal_x", "normal_y", "normal_z"} <= set(column):
        normals = np.stack([column["normal_x"], column["normal_y"], column["normal_z"]], axis=1)
    seen = np.isfinite(points).all(axis=1)  # an organised cloud's pixels without a return
    points = points[seen]
    if normals is not None:
        normals = normals[seen]
        if not np.isfinite(normals).all():
            normals = None
    return points, normals


def _header(data: bytes) -> tuple:
    """({keyword: [values]}, the data's offset) of a PCD file's header (up to its ``DATA`` line)."""
    head, at = {}, 0
    for _ in range(MAX_HEADER_LINES):
        end = data.find(b"\n", at)
        if end < 0:
            raise ValueError("no DATA line ends the header")
        line = data[at:end].decode("ascii", "replace").strip()
        at = end + 1
        if not line or line.startswith("#"):
            continue
        words = line.split()
        head[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            break
    else:
        raise ValueError("not a PCD header")
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if not head.get(key):
            raise ValueError(f"the header has no {key}")
    head.setdefault("COUNT", ["1"] * len(head["FIELDS"]))
    if "POINTS" not in head and not ("WIDTH" in head and "HEIGHT" in head):
        raise ValueError("the header has no POINTS")
    return head, at


def _ascii(body: bytes, n: int, width: int) -> np.ndarray:
    """(n, width) float64 of an ASCII PCD's data (``nan`` allowed)."""
    tokens = body.split()
    if len(tokens) < n * width:
        raise ValueError(f"truncated: {n} points of {width} values need {n * width} values, the file has {len(tokens)}")
    try:
        return np.array(tokens[:n * width]).astype(np.float64).reshape(n, width)
    except ValueError:
        raise ValueError("a value is not a number") from None


def lzf_decompress(src: bytes, size: int) -> bytes:
    """LZF (liblzf, which PCL's ``binary_compressed`` uses) decompressed into ``size`` bytes."""
    out = bytearray(size)
    i, o, n = 0, 0, len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            length = ctrl + 1
            if o + length > size or i + length > n:
                raise ValueError("corrupt compressed data")
            out[o:o + length] = src[i:i + length]
            i += length
            o += length
            continue
        length = ctrl >> 5  # a back reference
        if length == 7:
            if i >= n:
                raise ValueError("corrupt compressed data")
            length += src[i]
            i += 1
        if i >= n:
            raise ValueError("corrupt compressed data")
        ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        length += 2
        if ref < 0 or o + length > size:
            raise ValueError("corrupt compressed data")
        if ref + length <= o:
            out[o:o + length] = out[ref:ref + length]
        else:  # overlapping: a run repeating the last bytes
            for k in range(length):
                out[o + k] = out[ref + k]
        o += length
    if o != size:
        raise ValueError("the compressed data is shorter than it says")
    return bytes(out)


def write_pcd(path, points: np.ndarray, normals: np.ndarray | None = None) -> None:
    """A binary PCD (v0.7) of points (N, 3), with ``normals`` (N, 3) as ``normal_x normal_y normal_z`` if given, float32."""
    names = ["x", "y", "z"] + (["normal_x", "normal_y", "normal_z"] if normals is not None else [])
    arr = points if normals is None else np.hstack([points, normals])
    k, n = len(names), len(arr)
    header = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(names)}\nSIZE {' '.join(['4'] * k)}\n"
              f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {n}\nDATA binary\n")
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(np.ascontiguousarray(arr, dtype="<f4").tobytes())
