"""Reading and writing scans: meshes and point clouds, with or without normals.

A :class:`Scan` holds the raw data exactly as read (the scan's own units and frame).
:func:`load_scan` validates it and raises :class:`MeshregError` with one line on any problem.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from meshreg.errors import MeshregError

MESH_FORMATS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
POINT_FORMATS = (".ply", ".xyz", ".txt", ".csv", ".pts", ".pcd", ".npy", ".npz")
SUPPORTED = tuple(sorted(set(MESH_FORMATS + POINT_FORMATS)))
MIN_POINTS = 100
MAX_POINTS = 50_000_000


@dataclasses.dataclass
class Scan:
    """A scan as read from disk, in its own units and frame.

    points: (N, 3) float64; normals: (N, 3) or None; faces: (M, 3) int64 or None.
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    faces: np.ndarray | None = None
    path: str | None = None

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None and len(self.faces) > 0

    def __post_init__(self):
        validate(self)


def validate(scan: Scan) -> None:
    """Raise MeshregError unless ``scan`` is a usable point set or mesh."""
    name = scan.path or "scan"
    p = np.asarray(scan.points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise MeshregError(f"{name}: expected points of shape (N, 3), got {tuple(p.shape)}")
    if len(p) == 0:
        raise MeshregError(f"{name}: the file holds no points")
    if not np.isfinite(p).all():
        bad = int((~np.isfinite(p)).any(axis=1).sum())
        raise MeshregError(f"{name}: {bad} point(s) have NaN or infinite coordinates")
    if len(p) > MAX_POINTS:
        raise MeshregError(f"{name}: {len(p):,} points is more than the {MAX_POINTS:,} meshreg reads")
    if scan.faces is not None and len(scan.faces):
        f = np.asarray(scan.faces)
        if f.ndim != 2 or f.shape[1] != 3:
            raise MeshregError(f"{name}: expected triangle faces (M, 3), got {tuple(f.shape)}")
        if f.min() < 0 or f.max() >= len(p):
            raise MeshregError(f"{name}: faces index vertices that do not exist (max index {int(f.max())}, {len(p)} vertices)")
    with np.errstate(all="ignore"):
        n_unique = len(np.unique(p[: 10 * MIN_POINTS].round(9), axis=0))
    if n_unique < MIN_POINTS and len(p) > 10 * MIN_POINTS:  # the prefix was not enough: count all
        n_unique = len(np.unique(p.round(9), axis=0))
    if n_unique < MIN_POINTS and not (scan.faces is not None and len(scan.faces) and n_unique >= 4):
        raise MeshregError(f"{name}: only {n_unique} distinct points; at least {MIN_POINTS} are needed")
    extent = np.ptp(p, axis=0)
    if extent.max() <= 0:
        raise MeshregError(f"{name}: all points are identical")
    centred = p[:: max(1, len(p) // 200_000)] - p.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < 1e-9 * sv[0]:
        raise MeshregError(f"{name}: the points are collinear; a surface is needed")
    if scan.normals is not None:
        n = np.asarray(scan.normals)
        if n.shape != p.shape:
            raise MeshregError(f"{name}: normals have shape {tuple(n.shape)}, points {tuple(p.shape)}")
        if not np.isfinite(n).all():
            raise MeshregError(f"{name}: normals contain NaN or infinite values")


def load_scan(path: str | os.PathLike) -> Scan:
    """Read a mesh (OBJ, PLY, OFF, STL, GLB) or point cloud (PLY, XYZ/TXT/CSV/PTS, PCD, NPY/NPZ).

    Returns a validated :class:`Scan`; raises :class:`MeshregError` with one line otherwise.
    The file is only read, never modified.
    """
    path = Path(path)
    if not path.exists():
        raise MeshregError(f"{path}: no such file")
    if path.is_dir():
        raise MeshregError(f"{path}: is a folder, not a scan file")
    ext = path.suffix.lower()
    if ext not in SUPPORTED:
        raise MeshregError(f"{path}: unknown format '{ext or '(none)'}'; supported: {', '.join(SUPPORTED)}")
    if path.stat().st_size == 0:
        raise MeshregError(f"{path}: the file is empty")
    try:
        if ext in (".npy", ".npz"):
            points, normals, faces = _read_numpy(path)
        elif ext in (".xyz", ".txt", ".csv", ".pts"):
            points, normals, faces = _read_text(path)
        elif ext == ".pcd":
            from meshreg.pcd import read_pcd

            (points, normals), faces = read_pcd(path), None
        else:
            from meshreg.ply import read_ply

            fast = read_ply(path) if ext == ".ply" else None  # the common binary layout without trimesh; else trimesh's reader
            points, normals, faces = fast if fast is not None else _read_trimesh(path, ext)
    except MeshregError:
        raise
    except Exception as exc:  # a loader's own error: report it in one line
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, (AttributeError, KeyError, IndexError, TypeError)):  # the loader tripped over the file's contents
            msg = f"malformed or truncated: {msg}"
        raise MeshregError(f"{path}: could not read as {ext[1:].upper()} ({msg[:200]})") from None
    return Scan(points=points, normals=normals, faces=faces, path=str(path))


def _as_float(a, what, path) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "fiu":
        raise MeshregError(f"{path}: {what} are not numbers (dtype {a.dtype})")
    return np.ascontiguousarray(a, dtype=np.float64)


def _split_columns(arr, path):
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise MeshregError(f"{path}: expected an (N, 3) or (N, 6) array (xyz [+ normals]), got shape {tuple(arr.shape)}")
    arr = _as_float(arr, "values", path)
    return arr[:, :3].copy(), (arr[:, 3:6].copy() if arr.shape[1] == 6 else None)


def _read_numpy(path: Path):
    if path.suffix.lower() == ".npy":
        arr = np.load(path, allow_pickle=False)
        points, normals = _split_columns(arr, path)
        return points, normals, None
    with np.load(path, allow_pickle=False) as z:
        key = next((k for k in ("points", "vertices", "verts", "v") if k in z.files), None)
        if key is None:
            raise MeshregError(f"{path}: NPZ needs a 'points' (or 'vertices') array; found {', '.join(z.files) or 'nothing'}")
        points, normals = _split_columns(z[key], path)
        if "normals" in z.files:
            normals = _as_float(z["normals"], "normals", path)
        faces = np.asarray(z["faces"]).astype(np.int64) if "faces" in z.files else None
    return points, normals, faces


def _read_text(path: Path):
    """A text point cloud: one point a row, the first three columns x, y, z; the delimiter a comma, a semicolon or
    whitespace; a row naming the columns ("x,y,z") and a PTS file's first row (its point count) skipped. Normals
    are the first three later columns that are unit vectors on every row (``x y z nx ny nz``, or CloudCompare's
    ``x y z r g b nx ny nz``); colours and intensities (a PTS file's ``x y z i r g b``) are not normals."""
    import warnings

    delim, skip = _text_layout(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        arr = np.loadtxt(path, delimiter=delim, comments=("#", "//"), ndmin=2, skiprows=skip)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise MeshregError(f"{path}: expected x, y, z columns, got {arr.shape[1] if arr.ndim == 2 else 0} column(s)")
    arr = _as_float(arr, "values", path)
    normals = None
    for j in range(3, arr.shape[1] - 2):
        length = np.linalg.norm(arr[:, j:j + 3], axis=1)
        if len(arr) and np.all(np.abs(length - 1.0) < UNIT_SLACK):
            normals = arr[:, j:j + 3].copy()
            break
    return arr[:, :3].copy(), normals, None


UNIT_SLACK = 0.02  # a text column triple is normals if every row's length is within this of 1 (6 decimals written: ~1e-6)


def _text_layout(path: Path) -> tuple:
    """(delimiter for ``np.loadtxt``: "," ";" or None for whitespace, rows to skip) of a text point cloud: the delimiter of
    the first row that is not blank or a comment (a .csv's is a comma); skipped, the rows up to a row that names the
    columns ("x,y,z") or holds one number alone (a PTS file's point count; lines before it are skipped by
    ``np.loadtxt`` anyway)."""
    csv, skip = path.suffix.lower() == ".csv", 0
    with open(path, errors="replace") as f:
        for n, line in enumerate(f):
            text = line.split("#")[0].split("//")[0].strip()
            if not text:
                continue
            delim = "," if csv or "," in text else ";" if ";" in text else None
            values = [v for v in text.split(delim) if v.strip()]
            try:
                [float(v) for v in values]
            except ValueError:  # a row naming the columns
                return delim, n + 1
            if len(values) == 1 and skip == 0:  # a count alone (PTS): the layout is the next row's
                skip = n + 1
                continue
            return delim, skip
    return ("," if csv else None), skip


def _read_trimesh(path: Path, ext: str):
    import trimesh

    loaded = trimesh.load(str(path), process=False, force=None)
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if hasattr(g, "vertices")] if hasattr(loaded, "dump") else []
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
        if meshes:
            loaded = trimesh.util.concatenate(meshes)
        elif geoms:
            loaded = geoms[0]
        else:
            raise MeshregError(f"{path}: the file holds no geometry")
    if isinstance(loaded, trimesh.Trimesh):
        points = _as_float(loaded.vertices, "vertices", path)
        faces = np.asarray(loaded.faces, dtype=np.int64)
        normals = None
        if len(faces) == 0:
            faces = None
            normals = _ply_normals(loaded, len(points)) if ext != ".obj" else _obj_normals(path, len(points))
        return points, normals, faces
    if isinstance(loaded, trimesh.PointCloud):
        points = _as_float(loaded.vertices, "points", path)
        return points, _ply_normals(loaded, len(points)) if ext != ".obj" else _obj_normals(path, len(points)), None
    raise MeshregError(f"{path}: unsupported content ({type(loaded).__name__})")


def _ply_normals(geom, n: int):
    raw = getattr(geom, "metadata", {}).get("_ply_raw")
    if not raw or "vertex" not in raw:
        return None
    data = raw["vertex"]["data"]  # a structured array (binary files), or {property: (N,) array} (ASCII files)
    from meshreg.ply import NORMAL_NAMES

    names = tuple(data) if isinstance(data, dict) else (data.dtype.names or ())
    for triple in NORMAL_NAMES:
        if all(k in names for k in triple) and all(len(data[k]) == n for k in triple):
            return np.stack([np.asarray(data[k]).reshape(-1) for k in triple], axis=1).astype(np.float64)
    return None


def _obj_normals(path: Path, n: int):
    """An OBJ point cloud's normals (N, 3): its ``vn`` lines, where there is one for each of its ``n`` ``v`` lines; else None."""
    rows = []
    with open(path, errors="replace") as f:
        for line in f:
            if line.startswith("vn "):
                rows.append(line.split()[1:4])
    if len(rows) != n:
        return None
    try:
        return np.array(rows, dtype=np.float64).reshape(n, 3)
    except ValueError:
        return None


def save_scan(path, points, normals=None, faces=None, forbid: tuple = ()) -> None:
    """Write a point cloud or mesh; the format follows the extension (atomic write)."""
    from meshreg.io_utils import atomic_path

    path = Path(path)
    ext = path.suffix.lower()
    points = np.asarray(points, dtype=np.float64)
    with atomic_path(path, forbid) as tmp:
        if ext == ".npy":
            arr = points if normals is None else np.hstack([points, normals])
            with open(tmp, "wb") as fh:
                np.save(fh, arr)
        elif ext == ".npz":
            d = {"points": points}
            if normals is not None:
                d["normals"] = np.asarray(normals)
            if faces is not None:
                d["faces"] = np.asarray(faces, dtype=np.int64)
            with open(tmp, "wb") as fh:
                np.savez(fh, **d)
        elif ext in (".xyz", ".txt", ".pts", ".csv"):
            arr = points if normals is None else np.hstack([points, normals])
            np.savetxt(tmp, arr, fmt="%.6f", delimiter="," if ext == ".csv" else " ")
        elif ext == ".ply":
            from meshreg.ply import write_ply

            write_ply(tmp, points, faces, None if faces is not None else normals)
        elif ext == ".pcd":
            from meshreg.pcd import write_pcd

            if faces is not None:
                raise MeshregError(f"{path}: PCD holds points only; write a mesh as .ply, .obj or .npz")
            write_pcd(tmp, points, normals)
        elif ext in MESH_FORMATS:
            import trimesh

            if faces is None:
                raise MeshregError(f"{path}: {ext} needs faces; write points as .ply, .xyz or .npy")
            mesh = trimesh.Trimesh(points, faces, process=False)
            data = mesh.export(file_type=ext[1:])
            with open(tmp, "wb") as fh:
                fh.write(data if isinstance(data, bytes) else data.encode())
        else:
            raise MeshregError(f"{path}: cannot write format '{ext}'")


