"""Completing a partial scan with an implicit surface before registration (issue 5).

Two completions of oriented points (N, 3) (normals (N, 3) outward):

* ``field``: one SIREN signed distance field fitted to the scan alone (``meshreg.sdf``), closed by
  marching cubes: no prior, the unseen side is whatever the field extrapolates.
* ``space``: a code of a body shape space (``meshreg.sdf_space``, trained on Anny bodies) fitted to
  near-surface samples of the scan, the unseen side coming from the space's prior. The space lives
  in a canonical frame (z up, facing -y, centred), so the scan is first brought there by the rigid
  transform of a first registration's torso onto the template's.

``merge`` keeps every scan point and adds completion points only where the scan has none nearby,
so the registration still sees the measured surface where it exists.
"""
from __future__ import annotations

import numpy as np

from meshreg import geometry


def complete_with_field(points: np.ndarray, normals: np.ndarray, steps: int = 800, resolution: int = 96, seed: int = 0):
    """A closed mesh (V, 3), (F, 3) through the points, in their units and frame."""
    from meshreg.sdf import SdfOptions, extract_mesh, fit_sdf

    field = fit_sdf(points, normals, SdfOptions(steps=steps, seed=seed))
    return extract_mesh(field, resolution)


def canonical_transform(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (3, 3) and translation (3,) taking a registration (V, 3) in metres to the space's
    frame: its torso rigidly onto the rest template's (Kabsch), then its bounding box centred."""
    from meshreg import body
    from meshreg.align import umeyama

    torso = np.flatnonzero(body.vertex_parts() == body.PART_NAMES.index("torso"))
    sim = umeyama(vertices[torso], body.rest_vertices()[torso], with_scale=False)
    r, t = sim.rotation, sim.translation
    moved = vertices @ r.T + t
    centre = (moved.min(0) + moved.max(0)) / 2
    return r, t - centre


def complete_with_space(space, points: np.ndarray, normals: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                        resolution: int = 96, steps: int = 400, seed: int = 0):
    """A closed body mesh (V, 3), (F, 3) from the space's code fitted to the points (metres), given
    the rigid transform (rotation (3, 3), translation (3,)) of the scan into the space's frame."""
    from meshreg.sdf_space import decode_mesh, fit_code

    rng = np.random.default_rng(seed)
    p = points @ rotation.T + translation
    n = normals @ rotation.T
    # near-surface samples only: away from a partial scan its signed distance is unknown
    t = rng.normal(size=(len(p), 4)) * np.array([0.002, 0.005, 0.01, 0.02])
    x = (p[:, None] + t[..., None] * n[:, None]).reshape(-1, 3)
    z = fit_code(space, x, t.reshape(-1), steps=steps, seed=seed)
    v, f = decode_mesh(space, z, resolution)
    return (v - translation) @ rotation, f


def merge(points: np.ndarray, normals: np.ndarray | None, vertices: np.ndarray, faces: np.ndarray, gap: float,
          density: int = 40000, seed: int = 0):
    """The scan's points (N, 3) plus completion surface samples farther than ``gap`` from any of
    them: points (N + K, 3), normals (N + K, 3) or None, and K."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    cp, fid, _ = geometry.sample_surface(vertices, faces, density, rng)
    far = cKDTree(points).query(cp)[0] > gap
    extra = cp[far]
    pts = np.vstack([points, extra])
    nrm = None if normals is None else np.vstack([normals, geometry.face_normals(vertices, faces)[fid][far]])
    return pts, nrm, int(far.sum())
