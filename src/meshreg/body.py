"""Anny, the built-in body model: one cached model, posing, body parts.

Anny's frame: metres, z up, front is -y. Pose parameters are Anny's ``local-ref`` 4x4
local transforms (B, J, 4, 4) whose rotation axes are world-aligned at rest
(x: sagittal flexion, y: frontal ab/adduction, z: vertical twist).
"""
from __future__ import annotations

import contextlib
import functools
import io
import os
import warnings

import numpy as np
import torch

PART_NAMES = ("head", "torso", "arms", "hands", "legs", "feet")


@functools.lru_cache(maxsize=1)
def anny_model():
    """The default Anny model (13,718 vertices), float64, CPU. First call ~45-85 s, then < 1 s. A
    registration reads its constants from :func:`meshreg.anny_data.anny_data` instead (no import of
    anny); its forward pass makes the synthetic scans and their ground truth."""
    with _quiet():
        import anny

        model = anny.Anny()
    return model.eval()


@contextlib.contextmanager
def _quiet():
    """Silence what warp (Anny's skinning backend) prints, from Python and from C."""
    import sys

    buf_out, buf_err = io.StringIO(), io.StringIO()
    for s in (sys.stdout, sys.stderr):
        try:
            s.flush()
        except Exception:
            pass
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        with warnings.catch_warnings(), contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
            warnings.simplefilter("ignore")
            yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved + [devnull]:
            os.close(fd)


def faces() -> np.ndarray:
    """(F, 3) int64 triangles of Anny's default topology."""
    from meshreg.anny_data import anny_data

    return anny_data().faces.copy()


def bone_labels() -> list[str]:
    from meshreg.anny_data import anny_data

    return list(anny_data().bone_labels)


def phenotype_labels() -> list[str]:
    from meshreg.anny_data import anny_data

    return list(anny_data().phenotype_labels)


def identity_pose(batch: int = 1) -> torch.Tensor:
    """(B, J, 4, 4) identity local transforms (rest pose)."""
    return torch.eye(4, dtype=torch.float64)[None, None].repeat(batch, len(bone_labels()), 1, 1)


def pose_bodies(phenotypes: np.ndarray | None = None, poses: torch.Tensor | None = None) -> np.ndarray:
    """Posed vertices (B, V, 3) in metres for phenotypes (B, 6) in [0, 1] and poses (B, J, 4, 4)."""
    m = anny_model()
    if phenotypes is None:
        phenotypes = np.full((1 if poses is None else len(poses), len(m.phenotype_labels)), 0.5)
    ph = torch.as_tensor(np.asarray(phenotypes, dtype=np.float64))
    if poses is None:
        poses = identity_pose(len(ph))
    with torch.no_grad(), _quiet():
        out = m(pose_parameters=poses.to(m.dtype), phenotype_kwargs=ph)
    return out["vertices"].numpy()


def rest_bone_heads(phenotype=None) -> np.ndarray:
    """(J, 3) Anny's bone heads in metres at rest for a phenotype (6,) in [0, 1] (default all 0.5), by Anny's own forward."""
    m = anny_model()
    ph = np.full(len(m.phenotype_labels), 0.5) if phenotype is None else np.asarray(phenotype, np.float64)
    with torch.no_grad(), _quiet():
        out = m(pose_parameters=identity_pose(1), phenotype_kwargs=torch.as_tensor(ph)[None])
    return out["bone_poses"][0, :, :3, 3].numpy()


@functools.lru_cache(maxsize=1)
def rest_vertices() -> np.ndarray:
    """(V, 3) mean phenotype (all 0.5), rest pose (by :func:`meshreg.anny_params.rest_bodies`)."""
    from meshreg.anny_params import rest_bodies

    return rest_bodies(np.full((1, 6), 0.5))[0]


@functools.lru_cache(maxsize=1)
def dominant_bones() -> np.ndarray:
    """(V,) index into bone_labels() of each vertex's largest skinning weight."""
    from meshreg.anny_data import anny_data

    d = anny_data()
    idx, w = d.vertex_bone_indices, d.vertex_bone_weights
    return idx[np.arange(len(idx)), np.argmax(w, axis=1)]


@functools.lru_cache(maxsize=1)
def vertex_parts() -> np.ndarray:
    """(V,) int index into PART_NAMES, from each vertex's dominant bone."""
    labels = bone_labels()
    dominant = dominant_bones()

    def part_of(name: str) -> int:
        if name.startswith(("neck", "head", "eye")):
            return 0
        if name.startswith(("finger", "metacarpal", "wrist")):
            return 3
        if name.startswith(("shoulder", "upperarm", "lowerarm", "clavicle")):
            return 2
        if name.startswith(("foot", "toe")):
            return 5
        if name.startswith(("upperleg", "lowerleg")):
            return 4
        return 1

    table = np.array([part_of(n) for n in labels])
    return table[dominant]


SIDED_PART_NAMES = ("head", "torso", "left arm", "right arm", "left hand", "right hand", "left leg", "right leg",
                    "left foot", "right foot")


@functools.lru_cache(maxsize=1)
def vertex_sided_parts() -> np.ndarray:
    """(V,) int index into SIDED_PART_NAMES: :func:`vertex_parts` with the limbs split by side (the
    subject's left is Anny's ``.L``, at +x, the body facing -y)."""
    labels = bone_labels()
    left = np.array([labels[b].endswith(".L") for b in dominant_bones()])
    parts = vertex_parts()
    limb = {"arms": "arm", "hands": "hand", "legs": "leg", "feet": "foot"}
    names = [PART_NAMES[p] if p < 2 else ("left " if l else "right ") + limb[PART_NAMES[p]] for p, l in zip(parts, left)]
    index = {n: k for k, n in enumerate(SIDED_PART_NAMES)}
    return np.array([index[n] for n in names])


@functools.lru_cache(maxsize=1)
def mirror_vertices() -> np.ndarray:
    """(V,) the index of each vertex's mirror image across Anny's sagittal plane (x = 0; the rest
    mesh is left-right symmetric to 0.4 mm)."""
    from scipy.spatial import cKDTree

    rest = rest_vertices()
    return cKDTree(rest).query(rest * np.array([-1.0, 1.0, 1.0]))[1]


@functools.lru_cache(maxsize=1)
def mirror_bones() -> np.ndarray:
    """(J,) the index of each bone's mirror image (``.L`` <-> ``.R``; a bone on the midline is its own)."""
    labels = bone_labels()
    swap = {".L": ".R", ".R": ".L"}
    return np.array([labels.index(b[:-2] + swap[b[-2:]]) if b[-2:] in swap else i for i, b in enumerate(labels)])


@functools.lru_cache(maxsize=2)
def hand_subset(side: str = "R") -> tuple[np.ndarray, np.ndarray]:
    """The hand of Anny's body mesh: (vertex indices (H,) into the body, faces (F, 3) into them).

    Vertices whose dominant bone is the wrist, a metacarpal or a finger of that side, and the
    faces with all three corners among them (one connected piece, open at the wrist).
    """
    labels = bone_labels()
    dominant = dominant_bones()
    hand_bones = [i for i, n in enumerate(labels) if n.endswith("." + side) and n.startswith(("wrist", "finger", "metacarpal"))]
    keep = np.isin(dominant, hand_bones)
    f = faces()
    f = f[keep[f].all(axis=1)]
    used = np.unique(f)
    remap = -np.ones(len(keep), np.int64)
    remap[used] = np.arange(len(used))
    return used, remap[f]
