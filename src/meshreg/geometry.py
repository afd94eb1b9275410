"""Small geometry helpers on numpy arrays: edges, normals, borders, sampling, neighbours."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree


def _face_edges(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """(F, 3) triangles -> each face's three edges in its winding order, (3F, 2) int64, and n (vertex bound)."""
    faces = np.asarray(faces, np.int64)
    n = int(faces.max()) + 1 if faces.size else 1
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), n


def _edge_keys(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """(F, 3) triangles -> each face's three edges as int64 keys i * n + j (i < j), (3F,), and n."""
    e, n = _face_edges(faces)
    return e.min(1) * n + e.max(1), n


def _sorted_unique(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted distinct values, their counts) of int64 keys (K,), by one sort (np.unique's hashing is
    several times slower on millions of keys)."""
    keys = np.sort(keys)
    first = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(keys) else np.zeros(0, np.int64)
    return keys[first], np.diff(np.r_[first, len(keys)])


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(F, 3) triangles -> (E, 2) undirected edges, each counted once (i < j), sorted."""
    keys, n = _edge_keys(faces)
    keys, _ = _sorted_unique(keys)  # one int64 per edge: ~10x faster than np.unique(axis=0) on rows
    return np.stack([keys // n, keys % n], 1)


def mean_edge_length(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The mean length of a mesh's (V, 3), (F, 3) distinct edges, in the vertices' units."""
    e = unique_edges(faces)
    return float(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean()) if len(e) else 0.0


def boundary_vertices(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n_vertices,) bool: vertices on an edge used by exactly one face."""
    keys, n = _edge_keys(faces)
    uniq, counts = _sorted_unique(keys)
    border = uniq[counts == 1]
    mask = np.zeros(n_vertices, dtype=bool)
    mask[border // n] = True
    mask[border % n] = True
    return mask


def winding_disagreement(faces: np.ndarray) -> float:
    """The share of a mesh's edges shared by two faces (F, 3) that both run along them the same way:
    0 where the faces wind consistently (each such edge is i -> j in one face and j -> i in the other),
    about a half where each face's winding is random."""
    if not np.size(faces):
        return 0.0
    e, n = _face_edges(faces)
    _, counts = _sorted_unique(e.min(1) * n + e.max(1))
    shared = int((counts == 2).sum())
    _, same = _sorted_unique(e[:, 0] * n + e[:, 1])
    return float((same >= 2).sum()) / max(shared, 1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit face normals (zero for degenerate faces)."""
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return _normalise(n)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) area-weighted unit vertex normals of the deformed positions."""
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # (F, 3), length = 2 * area
    out = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    return _normalise(out)


def _normalise(n: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 1e-300)


def sample_surface(vertices, faces, count: int, rng: np.random.Generator):
    """Area-weighted uniform samples: points (count, 3), face index (count,), barycentric (count, 3)."""
    v = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    if area.sum() <= 0:
        raise ValueError("mesh has zero area")
    fid = rng.choice(len(faces), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    pts = np.einsum("nk,nkd->nd", bary, v[fid])
    return pts, fid, bary


def view_axes(view: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(right, up) unit image axes (3,) of an orthographic camera looking along -``view`` (3,), up as
    near +z as the view allows."""
    view = np.asarray(view, np.float64) / np.linalg.norm(view)
    right = np.cross([0.0, 0.0, 1.0], view)
    if np.linalg.norm(right) < 1e-6:  # looking straight down or up
        right = np.array([1.0, 0.0, 0.0])
    right = right / np.linalg.norm(right)
    return right, np.cross(view, right)


class Camera(NamedTuple):
    """The camera a single-view scan was taken from: unit axes (3,), ``view`` from the scene toward the camera
    and the image's ``right`` and ``up``, and ``eye`` (3,), a pinhole camera's centre (None: orthographic)."""
    view: np.ndarray
    right: np.ndarray
    up: np.ndarray
    eye: np.ndarray | None = None

    def sees(self, points: np.ndarray, normals: np.ndarray, pixel: float, min_cos: float = 0.05) -> np.ndarray:
        """:func:`visible_from` with this camera."""
        return visible_from(points, normals, self.view, self.right, self.up, pixel, min_cos, eye=self.eye)


# the distances (metres, from the scan's centroid along its mean normal) tried for a pinhole camera's eye (camera_of)
EYE_DISTANCES = (0.8, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0)
# a pinhole eye is taken where it leaves under this share of the points an orthographic camera leaves facing away from it
# (and EYE_MIN_GAIN fewer of all the points): measured on the views of ``benchmarks/case_set.py`` as prepared, an eye at
# 1.5-4 m on 21 of 24 depth-camera views 2 m away (0-0.6% of their points facing away from it, 0.1-1.7% from an orthographic
# camera) and on none of 60 orthographic views (BENCHMARKS "Session 50")
EYE_RATIO, EYE_MIN_GAIN = 0.5, 5e-4
FACING_AWAY_COS = -0.05  # a point whose normal's cosine with its ray to the camera is below this faces away from it


def facing_away(points: np.ndarray, normals: np.ndarray, view: np.ndarray, centre: np.ndarray, distances) -> np.ndarray:
    """(D,) the share of the points (N, 3) whose normals (N, 3) face away from a camera (their cosine with the ray to
    it below ``FACING_AWAY_COS``), for a pinhole camera at each of ``distances`` (D,) from ``centre`` (3,) along
    ``view`` (3,, unit); an infinite distance is the orthographic camera looking along -``view``."""
    rel = centre - points  # the ray to an eye at distance d is rel + d * view
    a, b = np.einsum("nd,nd->n", normals, rel), normals @ view
    q, r = np.einsum("nd,nd->n", rel, rel), rel @ view
    out = []
    for d in distances:
        cos = b if np.isinf(d) else (a + d * b) / np.sqrt(np.maximum(q + 2.0 * d * r + d * d, 1e-24))
        out.append(np.mean(cos < FACING_AWAY_COS))
    return np.array(out)


def camera_of(normals: np.ndarray, points: np.ndarray | None = None) -> Camera:
    """The camera a single-view scan was taken from, looking along minus the mean of its normals (N, 3): an
    orthographic one, or with the scan's ``points`` (N, 3, metres) a pinhole one whose eye lies on that line from
    the points' centroid at whichever of ``EYE_DISTANCES`` leaves the fewest points facing away from it, where that is
    clearly fewer than the orthographic camera leaves (``EYE_RATIO``, ``EYE_MIN_GAIN``): a depth sensor 2 m from a
    body sees its sides, the top of its head and its soles less than an orthographic camera does."""
    normals = np.asarray(normals, np.float64)
    view = normals.mean(axis=0)
    view = view / np.linalg.norm(view)
    right, up = view_axes(view)
    if points is None or len(points) == 0:
        return Camera(view, right, up)
    centre = np.asarray(points, np.float64).mean(axis=0)
    *away, ortho = facing_away(np.asarray(points, np.float64), normals, view, centre, EYE_DISTANCES + (np.inf,))
    k = int(np.argmin(away))
    if away[k] < EYE_RATIO * ortho and ortho - away[k] > EYE_MIN_GAIN:
        return Camera(view, right, up, centre + EYE_DISTANCES[k] * view)
    return Camera(view, right, up)


def camera_at(eye: np.ndarray, points: np.ndarray) -> Camera:
    """The pinhole camera whose eye (3,) is known (a depth sensor's own frame puts it at the origin), looking at the
    centroid of the points (N, 3) it saw."""
    eye = np.asarray(eye, np.float64)
    view = eye - np.asarray(points, np.float64).mean(axis=0)
    view = view / np.linalg.norm(view)
    return Camera(view, *view_axes(view), eye)


def visible_from(points: np.ndarray, normals: np.ndarray, view: np.ndarray, right: np.ndarray, up: np.ndarray,
                 pixel: float, min_cos: float = 0.05, eye: np.ndarray | None = None, focal: float | None = None) -> np.ndarray:
    """(N,) bool: the points (N, 3) a camera looking along -``view`` sees (image axes ``right``, ``up``; all unit
    (3,)): in each ``pixel``-sized cell (a z-buffer) the front-most, those within 1.5 cells of it whose normals
    (N, 3) face the camera (cosine above ``min_cos``). Orthographic, or with ``eye`` (3,) a pinhole camera there:
    rays through the eye, cells ``pixel`` wide at depth ``focal`` (default: the points' mean depth), normals facing
    each point's ray."""
    if eye is None:
        image = np.stack([points @ right, points @ up], axis=1)
        return front_most(image, points @ view, pixel) & (normals @ view > min_cos)
    ray = points - eye  # (N, 3)
    depth = -(ray @ view)  # along the optical axis, > 0 in front of the camera
    ahead = depth > 1e-6
    seen = np.zeros(len(points), bool)
    if ahead.any():
        scale = depth[ahead].mean() if focal is None else focal
        image = np.stack([ray[ahead] @ right, ray[ahead] @ up], axis=1) / depth[ahead, None] * scale
        seen[ahead] = front_most(image, -depth[ahead], pixel)
    facing = -np.einsum("nd,nd->n", normals, ray) / np.maximum(np.linalg.norm(ray, axis=1), 1e-12) > min_cos
    return seen & facing


def front_most(image: np.ndarray, nearness: np.ndarray, pixel: float) -> np.ndarray:
    """A z-buffer: (N,) bool, the points whose image positions (N, 2) share a ``pixel``-sized cell with
    no point more than 1.5 cells nearer the camera (``nearness`` (N,), larger = nearer)."""
    cell = np.floor(image / pixel).astype(np.int64)
    cell -= cell.min(axis=0)
    key = cell[:, 0] * (cell[:, 1].max() + 1) + cell[:, 1]
    front = np.full(key.max() + 1, -np.inf)
    np.maximum.at(front, key, nearness)
    return nearness > front[key] - 1.5 * pixel


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the first met), sorted."""
    keys = np.floor((points - points.min(0)) / voxel).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return np.sort(idx)


def _pca_normals(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unoriented unit normals from the PCA of each point's k nearest points (itself included),
    and those neighbours' indices (N, k)."""
    _, nbr = cKDTree(points).query(points, k=k, workers=-1)
    local = points[nbr] - points[nbr].mean(axis=1, keepdims=True)  # (N, k, 3)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))
    return vecs[:, :, 0].copy(), nbr  # the smallest eigenvalue's vector


def oriented_pca_normals(points: np.ndarray, reference: np.ndarray, k: int = 16) -> np.ndarray:
    """(N, 3) unit normals of points (N, 3) from local PCA (as :func:`estimate_normals`), each turned to
    agree with its reference normal (N, 3), which fixes the side (:func:`smoothed_vertex_normals` of a
    mesh scan)."""
    normals, _ = _pca_normals(points, min(k, len(points)))
    return normals * np.where(np.einsum("nd,nd->n", normals, reference) < 0, -1.0, 1.0)[:, None]


def smoothed_vertex_normals(vertices: np.ndarray, faces: np.ndarray, iterations: int) -> np.ndarray:
    """(V, 3) unit vertex normals, area-weighted, summed over each vertex's mesh neighbourhood this many
    rings deep (repeated averaging with the neighbours along the edges): on a fine, noisy mesh a face's
    normal is far off the surface and, where noise folds a triangle, points inward, while the sum over a
    patch (its rim's normal) keeps its side. Along the mesh, not through space, so touching surfaces
    (fingers, thighs) do not mix."""
    import scipy.sparse as sp

    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # (F, 3), length = 2 * area
    out = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(out, faces[:, k], n)
    if iterations > 0:
        a = _adjacency(len(vertices), faces) + sp.identity(len(vertices), format="csr")
        for _ in range(iterations):
            out = a @ out
            out /= max(float(np.abs(out).max()), 1e-300)  # sums grow as (degree + 1)^iterations
    return _normalise(out)


def normals_inward(points: np.ndarray, normals: np.ndarray) -> bool:
    """Whether a scan's normals (N, 3) point into its surface (a mesh whose faces wind the other way, a
    scanner's inward normals): fewer than half of the surface curves away from them
    (:func:`convex_share`) and, unless the scan is seen from one side (its mean normal longer than
    ``ONE_SIDED``), fewer than half point away from the points' centroid. With outward normals, on
    every scan of ``benchmarks/case_set.py`` (BENCHMARKS "Session 29"): the convex share 0.56-0.87 (a
    body is convex at a few centimetres); the centroid share 0.59-0.84 on full scans but down to 0.39 on
    single views; the mean normal's length at most 0.08 on full scans, at least 0.64 on single views."""
    if convex_share(points, normals) >= 0.5:
        return False
    if float(np.linalg.norm(normals.mean(axis=0))) > ONE_SIDED:
        return True
    away = float(np.mean(np.einsum("nd,nd->n", normals, points - points.mean(axis=0)) > 0))
    return away < 0.5


ONE_SIDED = 0.3  # normals_inward: a mean unit normal longer than this is a scan seen from one side


def convex_share(points: np.ndarray, normals: np.ndarray, k: int = 32, at_most: int = 10_000) -> float:
    """The share of points (N, 3) where the surface curves away from the normal (N, 3): the offsets
    of the ``k`` nearest points along it fall with their squared distance across it (a least-squares
    slope). On at most ``at_most`` points (a fixed subsample: ~5 cm neighbourhoods on a body)."""
    if len(points) > at_most:
        pick = np.random.default_rng(0).choice(len(points), at_most, replace=False)
        points, normals = points[pick], normals[pick]
    k = min(k, len(points))
    _, nbr = cKDTree(points).query(points, k=k, workers=-1)
    d = points[nbr[:, 1:]] - points[:, None]  # (n, k - 1, 3)
    along = np.einsum("nkd,nd->nk", d, normals)
    across = np.einsum("nkd,nkd->nk", d, d) - along**2
    across = across - across.mean(axis=1, keepdims=True)
    slope = np.einsum("nk,nk->n", across, along - along.mean(axis=1, keepdims=True))
    return float(np.mean(slope < 0))


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """(N, 3) unit normals from local PCA, consistently oriented (Hoppe et al. 1992).

    Orientation propagates over a minimum spanning tree of the k-NN graph, seeded with the
    highest point's normal pointing up (+z); for a closed body this points outward.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

    n = len(points)
    k = min(k, n)
    normals, nbr = _pca_normals(points, k)
    # weight edges by 1 - |n_i . n_j| so the tree follows smooth regions
    rows = np.repeat(np.arange(n), k - 1)
    cols = nbr[:, 1:].ravel()
    w = 1.0 - np.abs(np.einsum("nd,nd->n", normals[rows], normals[cols])) + 1e-6
    graph = coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    mst = minimum_spanning_tree(graph)
    mst = mst + mst.T
    n_comp, labels = connected_components(mst, directed=False)
    sign = np.ones(n)
    for c in range(n_comp):
        members = np.flatnonzero(labels == c)
        seed = members[np.argmax(points[members, 2])]
        if normals[seed, 2] < 0:
            normals[seed] *= -1
        order, pred = breadth_first_order(mst, seed, directed=False, return_predecessors=True)
        # a child flips relative to its parent; accumulate flips along BFS order
        flip = np.einsum("nd,nd->n", normals[order[1:]], normals[pred[order[1:]]]) < 0
        rel = np.ones(n)
        rel[order[1:]] = np.where(flip, -1.0, 1.0)
        for node in order[1:]:
            sign[node] = sign[pred[node]] * rel[node]
    return normals * sign[:, None]


def border_points(points: np.ndarray, normals: np.ndarray, k: int = 30, threshold: float = 0.45) -> np.ndarray:
    """(N,) bool: points on the border of a point cloud's surface.

    A border point's neighbours lie to one side: the tangential offset of their centroid,
    relative to their mean distance, exceeds ``threshold``.
    """
    tree = cKDTree(points)
    dist, nbr = tree.query(points, k=min(k, len(points)), workers=-1)
    off = points[nbr].mean(axis=1) - points
    off -= np.einsum("nd,nd->n", off, normals)[:, None] * normals
    scale = dist[:, 1:].mean(axis=1) + 1e-12
    return np.linalg.norm(off, axis=1) / scale > threshold


def border_outward(points: np.ndarray, normals: np.ndarray, at: np.ndarray, k: int = 30) -> np.ndarray:
    """(M, 3) unit vectors in the tangent plane at the points ``at`` (M,) indices, pointing away from
    their neighbours: out of the surface at a border point (:func:`border_points`)."""
    tree = cKDTree(points)
    _, nbr = tree.query(points[at], k=min(k, len(points)), workers=-1)
    off = points[at] - points[nbr].mean(axis=1)
    n = normals[at]
    off -= np.einsum("nd,nd->n", off, n)[:, None] * n
    return _normalise(off)


def _adjacency(n_vertices: int, faces: np.ndarray):
    """(V, V) sparse CSR 0/1 matrix of the mesh's edges, both directions."""
    import scipy.sparse as sp

    e = unique_edges(faces)
    return sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                         shape=(n_vertices, n_vertices)).tocsr()


def uniform_laplacian(n_vertices: int, faces: np.ndarray):
    """(V, V) sparse graph Laplacian I - D^-1 A over the mesh edges (isolated vertices: zero rows)."""
    import scipy.sparse as sp

    a = _adjacency(n_vertices, faces)
    deg = np.asarray(a.sum(axis=1)).ravel()
    inv = np.where(deg > 0, 1.0 / np.maximum(deg, 1), 0.0)
    return (sp.diags((deg > 0).astype(np.float64)) - sp.diags(inv) @ a).tocsr()
