"""Synthetic garments on Anny bodies, with ground truth (issue 4).

A garment is made on a posed Anny body (metres, z up) and knows, for each of its vertices, the body
surface point it came from (``gt``: a body triangle and barycentric coordinates).

* ``tshirt``, ``trousers``, ``jumpsuit``: the body region under the garment (from Anny's skinning
  weights: the region's bones hold at least half of a vertex's weight) pushed out along the normal
  by a smooth offset of 0.5-6 cm, with folds (a wave along the normal) and drape (a smooth slide
  along the surface, downward), then remeshed to its own topology (decimated and subdivided).
* ``dress``: one tube spanning both legs, a strapless dress from the armpits to the knees. Each ring
  follows the convex hull of the body's cross-section at its height, pushed out and flared toward the
  hem, with folds; its ground truth is the body point nearest to the hull point it was made from.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from meshreg import geometry

TYPES = ("tshirt", "trousers", "dress", "jumpsuit")
REGIONS = {
    "tshirt": ("spine", "clavicle", "shoulder01", "upperarm01"),
    "trousers": ("root", "pelvis", "upperleg", "lowerleg"),
}
REGIONS["jumpsuit"] = REGIONS["tshirt"] + REGIONS["trousers"]
OFFSET_RANGE = (0.005, 0.06)  # metres


@dataclasses.dataclass
class Garment:
    """vertices (G, 3), faces (H, 3): the garment; gt_face (G,), gt_bary (G, 3): the body triangle
    and barycentric coordinates of each vertex's true body point; body_vertices (V, 3),
    body_faces (F, 3): the body it was made on; params: the body's Anny parameters (for re-posing)."""

    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    gt_face: np.ndarray
    gt_bary: np.ndarray
    body_vertices: np.ndarray
    body_faces: np.ndarray
    params: object = None
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def gt(self) -> np.ndarray:
        """(G, 3) the true body point of each garment vertex."""
        return surface_point(self.body_vertices, self.body_faces, self.gt_face, self.gt_bary)


def surface_point(vertices, faces, face_ids, bary) -> np.ndarray:
    """(P, 3) points given by triangles (P,) and barycentric coordinates (P, 3)."""
    return np.einsum("pk,pkd->pd", bary, vertices[faces[face_ids]])


def closest_surface_point(vertices, faces, points):
    """Nearest point on a mesh to each point (P, 3): (triangle ids (P,), barycentrics (P, 3), points (P, 3))."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    cp, _, tri = trimesh.proximity.closest_point(mesh, points)
    with np.errstate(divide="ignore", invalid="ignore"):  # degenerate triangles: handled below
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], cp)
    bary = np.clip(np.nan_to_num(bary, nan=1 / 3), 0, 1)  # a degenerate triangle: its centre
    bary /= bary.sum(1, keepdims=True)
    return tri.astype(np.int64), bary, cp


def region_mask(bone_prefixes) -> np.ndarray:
    """(V,) bool: Anny vertices whose weight on bones starting with any prefix is at least 0.5."""
    from meshreg import body
    from meshreg.skinning import body_weights

    sel = np.array([lab.startswith(tuple(bone_prefixes)) for lab in body.bone_labels()])
    return body_weights()[:, sel].sum(1) >= 0.5


def _random_body(rng, wideness):
    from meshreg import body, poses
    from meshreg.anny_params import AnnyParams

    ph = rng.uniform(0.0, 1.0, 6)
    angles = poses.sample_pose_angles(rng, wideness) if wideness > 0 else {}
    pose_t = poses.angles_to_pose(angles, body.bone_labels()) if angles else None
    verts = body.pose_bodies(ph[None], pose_t)[0]
    params = AnnyParams.neutral()
    params.phenotype = ph
    return verts, body.faces(), with_pose(params, pose_t) if pose_t is not None else params


def with_pose(params, pose):
    """A copy of AnnyParams with the bones' rotations of Anny pose matrices (1, J, 4, 4); the root stays."""
    import copy

    from meshreg.rotations import rotmat_to_rotvec

    out = copy.deepcopy(params)
    out.pose = rotmat_to_rotvec(pose[0, :, :3, :3]).numpy()
    out.pose[0] = 0.0
    return out


def _smooth_field(points, rng, amplitude, wavelength, terms=4):
    """A smooth random scalar field on points (P, 3): a sum of plane waves, in [-amplitude, amplitude]."""
    k = rng.normal(size=(terms, 3))
    k *= (2 * np.pi / wavelength) / np.linalg.norm(k, axis=1, keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, terms)
    return amplitude * np.sin(points @ k.T + phase).mean(1) * np.sqrt(2)


def _remesh(v, f, rng):
    """Own topology: decimate by 60-75%, then subdivide once."""
    import fast_simplification
    import trimesh

    v2, f2 = fast_simplification.simplify(v.astype(np.float32), f.astype(np.int32), target_reduction=float(rng.uniform(0.6, 0.75)))
    v2, f2 = trimesh.remesh.subdivide(np.asarray(v2, np.float64), np.asarray(f2, np.int64))
    return np.asarray(v2), np.asarray(f2, np.int64)


def make_garment(kind: str, seed: int, wideness: float = 0.25, body=None) -> Garment:
    """A garment of ``kind`` (see TYPES) on a random Anny body (or ``body`` = (vertices, faces, params))."""
    from meshreg.errors import MeshregError

    if kind not in TYPES:
        raise MeshregError(f"unknown garment type '{kind}'; choose one of {', '.join(TYPES)}")
    rng = np.random.default_rng(seed)
    bv, bf, params = body if body is not None else _random_body(rng, wideness if kind != "dress" else min(wideness, 0.15))
    if kind == "dress":
        g = _dress(bv, bf, rng)
    else:
        g = _offset_region(bv, bf, kind, rng)
    g.params = params
    g.meta.update({"seed": seed, "kind": kind})
    return g


def _offset_region(bv, bf, kind, rng) -> Garment:
    mask = region_mask(REGIONS[kind])
    f = bf[mask[bf].all(1)]
    # the largest connected piece, renumbered
    import trimesh

    parts = trimesh.Trimesh(bv, f, process=False).split(only_watertight=False)
    big = max(parts, key=lambda m: len(m.faces))
    rv, rf = np.asarray(big.vertices), np.asarray(big.faces, np.int64)
    n = geometry.vertex_normals(rv, rf)
    base = rng.uniform(0.01, 0.035)
    off = base + _smooth_field(rv, rng, base * 0.5, rng.uniform(0.3, 0.6))  # loose and tight places
    off += _smooth_field(rv, rng, rng.uniform(0.003, 0.012), rng.uniform(0.06, 0.12), terms=6)  # folds
    off = np.clip(off, *OFFSET_RANGE)
    # drape: a slide along the surface toward -z, smooth, up to ~2 cm
    down = np.array([0, 0, -1.0]) + n[:, 2:3] * n  # -z projected on the tangent plane
    slide = np.abs(_smooth_field(rv, rng, rng.uniform(0.005, 0.02), rng.uniform(0.15, 0.3)))
    gv = rv + n * off[:, None] + down * slide[:, None]
    gv = _keep_outside(gv, rv, n, bv, bf)
    # own topology; each new vertex's truth is found on the offset region it lies on
    nv, nf = _remesh(gv, rf, rng)
    tri, bary, _ = closest_surface_point(gv, rf, nv)
    # the region triangle's body point: the same barycentrics on the body surface
    region_pts = surface_point(rv, rf, tri, bary)
    gt_face, gt_bary, _ = closest_surface_point(bv, bf, region_pts)
    return Garment(kind, nv, nf, gt_face, gt_bary, bv, bf, meta={"offset_m": [float(off.min()), float(off.max())]})


def _keep_outside(gv, rv, n, bv, bf, rounds=3):
    """Shrink offsets where a garment vertex came closer to another body part than half its offset
    (between the legs, under the arms), so the garment stays outside the body."""
    from scipy.spatial import cKDTree

    tree = cKDTree(bv)
    bn = geometry.vertex_normals(bv, bf)
    for _ in range(rounds):
        d, j = tree.query(gv)
        off = np.linalg.norm(gv - rv, axis=1)
        inside = ((gv - bv[j]) * bn[j]).sum(1) < 0.003
        bad = inside | (d < 0.4 * off)
        if not bad.any():
            break
        gv[bad] = rv[bad] + (gv[bad] - rv[bad]) * 0.5
    return gv


def _dress(bv, bf, rng, rings: int = 36, around: int = 72) -> Garment:
    from scipy.spatial import ConvexHull

    keep = region_mask(("spine", "pelvis", "root", "upperleg", "lowerleg"))
    top, bottom = _dress_span(bv)
    zs = np.linspace(top, bottom, rings)
    theta = np.linspace(0, 2 * np.pi, around, endpoint=False)
    dirs = np.stack([np.cos(theta), np.sin(theta)], 1)
    base = rng.uniform(0.008, 0.025)
    flare = rng.uniform(0.02, 0.06)
    fold_amp, fold_k = rng.uniform(0.003, 0.012), rng.integers(5, 11)
    fold_phase = rng.uniform(0, 2 * np.pi)
    verts, hull_pts = [], []
    pts = bv[keep]
    centre_prev = None
    for k, z in enumerate(zs):
        slab = pts[np.abs(pts[:, 2] - z) < 0.015][:, :2]
        hull = slab[ConvexHull(slab).vertices]
        c = hull.mean(0) if centre_prev is None else 0.5 * (hull.mean(0) + centre_prev)
        centre_prev = c
        r = _ray_polygon(c, dirs, hull)
        t = k / (rings - 1)
        out = base + flare * t ** 2 + fold_amp * (0.3 + t) * np.sin(fold_k * theta + fold_phase)
        verts.append(np.c_[c + dirs * (r + np.maximum(out, OFFSET_RANGE[0]))[:, None], np.full(around, z)])
        hull_pts.append(np.c_[c + dirs * r[:, None], np.full(around, z)])
    gv, hp = np.concatenate(verts), np.concatenate(hull_pts)
    faces = []
    for k in range(rings - 1):
        for j in range(around):
            a, b = k * around + j, k * around + (j + 1) % around
            c, d = a + around, b + around
            faces += [[a, c, b], [b, c, d]]
    gf = np.array(faces, np.int64)
    gt_face, gt_bary, _ = closest_surface_point(bv, bf, hp)
    return Garment("dress", gv, gf, gt_face, gt_bary, bv, bf, meta={"flare_m": float(flare), "base_m": float(base)})


def _ray_polygon(c, dirs, poly):
    """Distance from c (2,) along each unit direction (K, 2) to a convex polygon (N, 2) around it."""
    a, b = poly, np.roll(poly, -1, axis=0)
    e = b - a  # (N, 2)
    w = a - c  # (N, 2)
    den = dirs[:, None, 0] * e[None, :, 1] - dirs[:, None, 1] * e[None, :, 0]  # (K, N)
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
    s = (w[None, :, 0] * dirs[:, None, 1] - w[None, :, 1] * dirs[:, None, 0]) / den
    ok = (s >= -1e-9) & (s <= 1 + 1e-9) & (t > 0)
    return np.where(ok, t, np.inf).min(1)


def _dress_span(bv) -> tuple[float, float]:
    """(top, bottom) heights of the dress on this posed body: the upper chest (the top of the
    spine03 bone's vertices, just under the armpits) and the knees (the top of the lower legs)."""
    from meshreg import body

    labels, dominant = body.bone_labels(), body.dominant_bones()
    chest = bv[dominant == labels.index("spine03"), 2].max()
    knee = min(bv[dominant == labels.index(f"lowerleg01.{s}"), 2].max() for s in "LR")
    return float(chest), float(knee)
