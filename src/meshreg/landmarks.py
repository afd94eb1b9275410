"""Landmark files: a JSON list of {"vertex": <template vertex index>, "point": [x, y, z]}."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from meshreg.errors import MeshregError


def load_landmarks(path, n_template_vertices: int):
    """Read a landmark file -> (idx (L,) int64, points (L, 3)) in the scan's units and frame."""
    path = Path(path)
    if not path.exists():
        raise MeshregError(f"{path}: no such landmark file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MeshregError(f"{path}: not valid JSON ({str(exc).splitlines()[0]})") from None
    return parse_landmarks(data, n_template_vertices, str(path))


def parse_landmarks(data, n_template_vertices: int, name: str = "landmarks"):
    if not isinstance(data, list) or not data:
        raise MeshregError(f"{name}: expected a non-empty JSON list of {{\"vertex\": i, \"point\": [x, y, z]}}")
    idx, pts = [], []
    for k, item in enumerate(data):
        if not isinstance(item, dict) or "vertex" not in item or "point" not in item:
            raise MeshregError(f"{name}: entry {k} needs 'vertex' and 'point'")
        v, p = item["vertex"], item["point"]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < n_template_vertices:
            raise MeshregError(f"{name}: entry {k} has vertex {v!r}; expected an integer in [0, {n_template_vertices})")
        if not isinstance(p, (list, tuple)) or len(p) != 3 or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in p):
            raise MeshregError(f"{name}: entry {k} has point {p!r}; expected [x, y, z]")
        if not np.all(np.isfinite(p)):
            raise MeshregError(f"{name}: entry {k} has a NaN or infinite coordinate")
        idx.append(v)
        pts.append(p)
    idx = np.asarray(idx, np.int64)
    if len(np.unique(idx)) != len(idx):
        raise MeshregError(f"{name}: a template vertex appears more than once")
    return idx, np.asarray(pts, np.float64)
