"""Synthetic shape families of the implicit-shapes seed, with their signed distances (issue 5).

The ellipsoid and metaballs live in ``meshreg.synth``; here are the 2D Bezier curves, the random
star-shaped 2D/3D point clouds and Anny bodies as a family, plus signed-distance samples of any
closed surface, the training data of a shape space. Signed distances are negative inside.
"""
from __future__ import annotations

import numpy as np

from meshreg import geometry

FAMILIES = ("ellipsoid", "metaballs", "bezier", "blob2d", "blob3d", "anny")


# ---- 2D Bezier curves ------------------------------------------------------------------------


def bezier_curve(seed: int, segments: int = 5, samples: int = 64) -> np.ndarray:
    """A closed, smooth 2D curve made of cubic Bezier segments: polyline (segments*samples, 2), ccw.

    Anchors sit at random radii around a circle; the tangent handles are set so consecutive segments
    join with a continuous tangent (C1), so the curve is simple and star-shaped about the origin."""
    rng = np.random.default_rng(seed)
    ang = np.arange(segments) * 2 * np.pi / segments + rng.uniform(-0.25, 0.25, segments)  # stays sorted
    rad = rng.uniform(0.45, 0.9, segments)
    anchors = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    tang = np.stack([-np.sin(ang), np.cos(ang)], 1) * (rad * 2 * np.pi / segments / 3)[:, None]
    t = np.linspace(0, 1, samples, endpoint=False)[:, None]
    out = []
    for i in range(segments):
        p0, p3 = anchors[i], anchors[(i + 1) % segments]
        p1, p2 = p0 + tang[i], p3 - tang[(i + 1) % segments]
        out.append((1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t ** 2 * p2 + t ** 3 * p3)
    return np.concatenate(out)


def polygon_sdf(query: np.ndarray, polygon: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Exact signed distance of 2D points (P, 2) to a closed polyline (N, 2): negative inside."""
    if len(query) > chunk:
        return np.concatenate([polygon_sdf(q, polygon, chunk) for q in np.array_split(query, -(-len(query) // chunk))])
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a  # (N, 2)
    ap = query[:, None, :] - a[None]  # (P, N, 2)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0, 1)
    dist = np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(1)
    # even-odd rule: a ray to +x crosses the polyline an odd number of times from inside
    y, x = query[:, 1:2], query[:, 0:1]
    cond = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    xint = a[None, :, 0] + (y - a[None, :, 1]) * ab[None, :, 0] / np.where(ab[None, :, 1] == 0, 1e-18, ab[None, :, 1])
    inside = (cond & (x < xint)).sum(1) % 2 == 1
    return np.where(inside, -dist, dist)


def polyline_normals(polygon: np.ndarray) -> np.ndarray:
    """Outward unit normals (N, 2) at the vertices of a ccw closed polyline."""
    tangent = np.roll(polygon, -1, axis=0) - np.roll(polygon, 1, axis=0)
    n = np.stack([tangent[:, 1], -tangent[:, 0]], 1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# ---- random star-shaped point clouds (2D and 3D) -------------------------------------------------


def _radius(directions: np.ndarray, coeffs: np.ndarray, freqs: np.ndarray) -> np.ndarray:
    """r(d) = 0.6 + sum_k c_k sin(f_k . d + phase_k) (a smooth random function on the sphere)."""
    return 0.6 + (coeffs[:, 0] * np.sin(directions @ freqs.T + coeffs[:, 1])).sum(-1)


def blob(seed: int, dim: int = 3, n_points: int = 2000, terms: int = 6):
    """A random star-shaped closed curve (dim 2) or surface (dim 3), sampled as points (n, dim) with
    outward normals (n, dim), plus its radius function r(direction) for checks."""
    rng = np.random.default_rng(seed)
    coeffs = np.stack([rng.uniform(0, 0.25 / terms * 2, terms), rng.uniform(0, 2 * np.pi, terms)], 1)
    freqs = rng.normal(size=(terms, dim)) * 1.5

    def radius(d):
        return _radius(d, coeffs, freqs)

    d = rng.normal(size=(n_points, dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = d * radius(d)[:, None]
    # the normal of {x : |x| = r(x/|x|)} is along grad(|x| - r(x/|x|))
    eps = 1e-5
    g = np.zeros_like(pts)
    for k in range(dim):
        e = np.zeros(dim)
        e[k] = eps

        def phi(x):
            nx = np.linalg.norm(x, axis=1)
            return nx - radius(x / nx[:, None])

        g[:, k] = (phi(pts + e) - phi(pts - e)) / (2 * eps)
    return pts, g / np.linalg.norm(g, axis=1, keepdims=True), radius


# ---- Anny bodies as a family ------------------------------------------------------------------


def anny_bodies(count: int, seed: int = 0, wideness: float = 0.35) -> np.ndarray:
    """(count, V, 3) Anny bodies in metres (z up), random phenotype and everyday poses, each centred
    on its bounding box (so a shape space of them is translation-free)."""
    import torch

    from meshreg import body, poses

    rng = np.random.default_rng(seed)
    ph = rng.uniform(0.0, 1.0, size=(count, 6))
    labels = body.bone_labels()
    pose = torch.cat([poses.angles_to_pose(poses.sample_pose_angles(rng, wideness), labels) for _ in range(count)]) \
        if wideness > 0 else None
    verts = body.pose_bodies(ph, pose)
    return verts - (verts.min(1, keepdims=True) + verts.max(1, keepdims=True)) / 2


# ---- signed-distance samples of a surface ---------------------------------------------------------


def sdf_samples(points: np.ndarray, normals: np.ndarray, count: int, rng: np.random.Generator,
                sigmas=(0.005, 0.03), uniform: float = 0.1, box: float = 1.0):
    """Signed-distance samples (count, D), (count,) near an oriented surface given by dense points
    (N, D) with unit normals (N, D), D = 2 or 3.

    Most samples are p + t n with t ~ N(0, sigma^2) (DeepSDF's near-surface sampling); a fraction
    ``uniform`` is uniform in [-box, box]^D. Each sample's distance is its nearest surface point's
    distance, signed by that point's normal: exact up to the sampling density for closed surfaces."""
    from scipy.spatial import cKDTree

    n_uni = int(count * uniform)
    n_near = count - n_uni
    idx = rng.integers(0, len(points), n_near)
    sig = np.asarray(sigmas)[rng.integers(0, len(sigmas), n_near)]
    t = rng.normal(size=n_near) * sig
    x = np.vstack([points[idx] + t[:, None] * normals[idx], rng.uniform(-box, box, size=(n_uni, points.shape[1]))])
    d, j = cKDTree(points).query(x)
    sign = np.sign(((x - points[j]) * normals[j]).sum(1))
    sign[sign == 0] = 1
    return x, sign * d


def surface_points(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator):
    """(count, 3) points on a mesh with their face normals (count, 3)."""
    pts, fid, _ = geometry.sample_surface(vertices, faces, count, rng)
    return pts, geometry.face_normals(vertices, faces)[fid]


# ---- datasets of a family -----------------------------------------------------------------------


def family_dataset(family: str, count: int, seed: int = 0, n_surface: int = 4096, n_samples: int = 16384,
                   n_dense: int = 40000):
    """Training data for a shape space of ``count`` shapes of ``family`` (see FAMILIES).

    Returns a dict of arrays: surface (S, n_surface, D) and normals (S, n_surface, D) (oriented
    surface points), samples (S, n_samples, D) and distances (S, n_samples) (signed-distance
    samples), dense (S, n_dense // 4, D) (reference surface points for Chamfer), in data units
    (metres for Anny bodies)."""
    from meshreg import synth
    from meshreg.errors import MeshregError

    if family not in FAMILIES:
        raise MeshregError(f"unknown family '{family}'; choose one of {', '.join(FAMILIES)}")
    if count < 1:
        raise MeshregError("need at least one shape")
    rng = np.random.default_rng(seed)
    shapes = []  # (dense points (N, D), dense normals (N, D), exact sdf function or None)
    if family == "anny":
        from meshreg import body

        faces = body.faces()
        for v in anny_bodies(count, seed):
            shapes.append((*surface_points(v, faces, n_dense, rng), None))
    for i in range(0 if family == "anny" else count):
        s = seed * 100_003 + i
        if family == "ellipsoid":
            axes = np.random.default_rng(s).uniform(0.08, 0.35, 3)
            v, f = synth.ellipsoid(tuple(axes))
            shapes.append((*surface_points(v, f, n_dense, rng), None))
        elif family == "metaballs":
            v, f = synth.metaballs(s)
            v = v - (v.min(0) + v.max(0)) / 2
            shapes.append((*surface_points(v, f, n_dense, rng), None))
        elif family == "bezier":
            poly = bezier_curve(s, samples=200)
            dense = bezier_curve(s, samples=n_dense // 5)
            shapes.append((dense, polyline_normals(dense), lambda q, poly=poly: polygon_sdf(q, poly)))
        else:
            p, n, _ = blob(s, 2 if family == "blob2d" else 3, n_dense)
            shapes.append((p, n, None))
    out = {k: [] for k in ("surface", "normals", "samples", "distances", "dense")}
    box = max(float(np.abs(p).max()) for p, _, _ in shapes) * 1.1
    for p, n, exact in shapes:
        pick = rng.choice(len(p), n_surface, replace=len(p) < n_surface)
        out["surface"].append(p[pick])
        out["normals"].append(n[pick])
        x, d = sdf_samples(p, n, n_samples, rng, sigmas=(0.005 * box, 0.03 * box), box=box)
        if exact is not None:
            d = exact(x)
        out["samples"].append(x)
        out["distances"].append(d)
        out["dense"].append(p[rng.choice(len(p), n_dense // 4, replace=False)])
    return {k: np.stack(v) for k, v in out.items()}
