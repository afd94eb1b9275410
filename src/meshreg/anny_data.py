"""Anny's constants, cached on disk: what meshreg's own body code reads (the rest model, kinematics,
skinning, the template), so that a registration neither imports anny (which imports roma, which
imports torch's compiler stack: ~1 s) nor builds its model (~0.3 s once its assets are parsed).

Built from the real model (:func:`meshreg.body.anny_model`) on first use and written to
``$MESHREG_CACHE_DIR`` (default ``~/.cache/meshreg``) as one ``.npz`` (~50 MB), keyed by Anny's version
and ``FORMAT``. A file that cannot be read is rebuilt; a directory that cannot be written leaves the
data in memory only. Anny's own forward pass (synthetic scans, their ground truth, anthropometry)
still goes through Anny.
"""
from __future__ import annotations

import functools
import itertools
import os
import tempfile

import numpy as np
import torch

FORMAT = 1  # raise when the arrays below change


class AnnyData:
    """Anny's default model (13,718 vertices, 104 bones, 6 phenotypes), as arrays:

    - ``faces`` (F, 3) int64 triangles; ``bone_labels``, ``phenotype_labels`` (lists of str);
      ``bone_parents`` (J,) int64, the root's -1 (parents come before their children);
    - ``vertex_bone_indices`` (V, K) int64 and ``vertex_bone_weights`` (V, K): the skinning;
    - ``template_vertices`` (V, 3) and ``blendshapes`` (C, V, 3), float64 tensors;
    - ``anchors``: per phenotype, its interpolation anchors (increasing);
    - ``template_bone_heads`` (J, 3), ``bone_heads_blendshapes`` (C, J, 3),
      ``bone_template_orientation_matrices`` (J, 3, 3), ``bone_orientation_blendshapes`` (C, J, 3, 3),
      ``root_identity_orientation``: the rest skeleton;
    - ``chain_order`` (J,), ``chain_parent`` (J,), ``chain_levels`` (L, 2): the kinematic tree's depth
      levels as slices of ``chain_order``; ``reference_bone_orientations`` (J, 3, 3);
    - ``cell_segments`` (S, 6) and ``cell_corner_coefficients`` (S, 64, C): Anny's blendshape
      coefficients at the 64 corners of each cell of the anchor grid (:func:`cell_corners`);
    - ``default_rest``: Anny's rest model is 0.6.2's default (cached bone orientations, no refiner,
      no extrapolation), the one :func:`meshreg.anny_params.rest_model` writes out.
    """

    dtype = torch.float64

    def __init__(self, arrays: dict):
        a = {k: np.asarray(v) for k, v in arrays.items()}
        self.faces = a["faces"].astype(np.int64, copy=False)
        self.bone_labels = [str(s) for s in a["bone_labels"]]
        self.phenotype_labels = [str(s) for s in a["phenotype_labels"]]
        self.bone_parents = a["bone_parents"].astype(np.int64, copy=False)
        self.vertex_bone_indices = a["vertex_bone_indices"].astype(np.int64, copy=False)
        self.vertex_bone_weights = a["vertex_bone_weights"].astype(np.float64, copy=False)
        self.template_vertices = torch.from_numpy(a["template_vertices"].astype(np.float64, copy=False))
        self.blendshapes = torch.from_numpy(a["blendshapes"].astype(np.float64, copy=False))
        self.anchors = tuple(a[f"anchors_{i}"].astype(np.float64, copy=False) for i in range(len(self.phenotype_labels)))
        for k in ("template_bone_heads", "bone_heads_blendshapes", "bone_template_orientation_matrices",
                  "bone_orientation_blendshapes", "reference_bone_orientations"):
            setattr(self, k, a[k].astype(np.float64, copy=False))
        self.root_identity_orientation = bool(a["root_identity_orientation"])
        self.chain_order, self.chain_parent = a["chain_order"].astype(np.int64, copy=False), a["chain_parent"].astype(np.int64, copy=False)
        self.chain_levels = a["chain_levels"].astype(np.int64, copy=False)
        self.cell_segments = a["cell_segments"].astype(np.int64, copy=False)
        self.cell_corner_coefficients = a["cell_corner_coefficients"].astype(np.float64, copy=False)
        self.default_rest = bool(a["default_rest"])

    @property
    def bone_count(self) -> int:
        return len(self.bone_labels)

    def corner_coefficients(self, seg: tuple) -> np.ndarray:
        """(64, C) Anny's blendshape coefficients at the corners of cell ``seg`` (:func:`cell_corners`)."""
        hit = np.flatnonzero((self.cell_segments == np.asarray(seg)).all(1))
        if not len(hit):
            raise KeyError(f"no anchor cell {seg}")
        return self.cell_corner_coefficients[hit[0]]


def cell_corners(anchors: tuple, seg: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A cell of the anchor grid (per phenotype, the index of the anchor ending its segment): its corner
    ``lo`` (6,), ``width`` (6,) and which end each of its 64 corners takes (64, 6) bool, the first
    phenotype slowest (the corners: ``lo + bits * width``)."""
    lo = np.array([a[s - 1] for a, s in zip(anchors, seg)])
    width = np.array([a[s] - a[s - 1] for a, s in zip(anchors, seg)])
    bits = np.array(list(itertools.product((0, 1), repeat=len(seg))), dtype=bool)
    return lo, width, bits


def anny_version() -> str:
    try:
        import importlib.metadata

        return importlib.metadata.version("anny")
    except Exception:
        return "unknown"


def cache_root() -> str:
    """meshreg's cache folder: ``$MESHREG_CACHE_DIR``, else ``~/.cache/meshreg``."""
    return os.environ.get("MESHREG_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "meshreg")


def cache_path() -> str:
    return os.path.join(cache_root(), f"anny-{anny_version()}-data{FORMAT}.npz")


def write_cache(path: str, arrays: dict) -> None:
    """``arrays`` as an .npz at ``path``, atomically (a reader beside us sees no file, the old one or the whole
    new one); nothing where the folder is not writable (the caller keeps the data in memory)."""
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=os.path.dirname(path))
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **arrays)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    except OSError:
        pass


def build_arrays() -> dict:
    """The arrays of :class:`AnnyData`, read from Anny's model (imports and builds it)."""
    from meshreg import body

    m = body.anny_model()
    labels = list(m.phenotype_labels)
    anchors = tuple(m.anchors[k].numpy().astype(np.float64, copy=False) for k in labels)
    segs = list(itertools.product(*[range(1, len(a)) for a in anchors]))
    corners = []
    with torch.no_grad():
        for seg in segs:
            lo, width, bits = cell_corners(anchors, seg)
            _, ph, lc, fa = m.get_tensor_inputs(None, torch.from_numpy(lo + bits * width).to(m.dtype), None, None)
            corners.append(m._get_phenotype_blendshape_coefficients(ph, lc, fa).numpy())
    _, order, _, parent = (t.numpy() for t in m.kinematic_chain_indices)
    out = {
        "faces": m.faces.numpy().astype(np.int64), "bone_labels": np.array(m.bone_labels), "phenotype_labels": np.array(labels),
        "bone_parents": np.asarray(m.bone_parents, np.int64),
        "vertex_bone_indices": m.vertex_bone_indices.numpy(), "vertex_bone_weights": m.vertex_bone_weights.numpy(),
        "template_vertices": m.template_vertices.numpy(), "blendshapes": m.blendshapes.numpy(),
        "template_bone_heads": m.template_bone_heads.numpy(), "bone_heads_blendshapes": m.bone_heads_blendshapes.numpy(),
        "bone_template_orientation_matrices": m.bone_template_orientation_matrices.numpy(),
        "bone_orientation_blendshapes": m.bone_orientation_blendshapes.numpy(),
        "root_identity_orientation": np.array(bool(m.root_identity_orientation)),
        "reference_bone_orientations": m.reference_bone_orientations.numpy(),
        "chain_order": order, "chain_parent": parent, "chain_levels": np.array([list(x) for x in m.kinematic_chain_levels]),
        "cell_segments": np.array(segs, np.int64), "cell_corner_coefficients": np.stack(corners),
        "default_rest": np.array(m.bone_orientation == "cached" and m.rest_orientation_refiner is None
                                 and not m.extrapolate_phenotypes),
    }
    out.update({f"anchors_{i}": a for i, a in enumerate(anchors)})
    return out


@functools.lru_cache(maxsize=1)
def anny_data() -> AnnyData:
    """Anny's constants: from the cache file, else built from Anny's model (and the file written)."""
    path = cache_path()
    try:
        with np.load(path, allow_pickle=False) as f:
            if int(f["format"]) == FORMAT:
                return AnnyData({k: f[k] for k in f.files})
    except Exception:  # missing, truncated or from another format: rebuilt below
        pass
    arrays = build_arrays()
    write_cache(path, {"format": np.array(FORMAT), **arrays})
    return AnnyData(arrays)
