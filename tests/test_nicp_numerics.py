"""NICP's linear system against a slow dense reference built term by term."""
import numpy as np
import pytest
import trimesh

from meshreg.methods import nicp
from meshreg.methods.sparse_solve import FixedPatternSystem, dense_solve


def _sphere():
    s = trimesh.creation.icosphere(subdivisions=1)
    return np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)


def slow_cost(x, v, edges, w, u, alpha, gamma):
    """The Amberg cost written out per vertex and per edge."""
    x = x.reshape(-1, 4, 3)
    g = np.diag([1, 1, 1, gamma])
    data = sum(w[i] * np.sum((np.r_[v[i], 1] @ x[i] - u[i]) ** 2) for i in range(len(v)))
    stiff = sum(np.sum((g @ (x[i] - x[j])) ** 2) for i, j in edges)
    return data + alpha**2 * stiff


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_solve_matches_dense_and_minimises_cost(dtype, rng):
    v, f = _sphere()
    v = v.astype(dtype).astype(float)
    edges = nicp.unique_edges(f) if hasattr(nicp, "unique_edges") else __import__("meshreg.geometry", fromlist=["x"]).unique_edges(f)
    gamma, alpha = 1.0, 2.5
    w = rng.uniform(0, 1, len(v))
    w[:5] = 0.0  # rejected matches
    u = v * 1.2 + rng.normal(size=v.shape) * 0.05
    s = nicp.stiffness_matrix(edges, len(v), gamma)
    blocks, rhs = nicp.data_blocks(v, w, u)
    fast = FixedPatternSystem(s, len(v)).solve(alpha**2, blocks, rhs)
    slow = dense_solve(alpha**2, s, blocks, rhs)
    np.testing.assert_allclose(fast, slow, rtol=1e-7, atol=1e-9)
    # the solution is the minimum of the cost written out term by term
    c0 = slow_cost(fast, v, edges, w, u, alpha, gamma)
    for _ in range(5):
        pert = fast + rng.normal(size=fast.shape) * 1e-3
        assert slow_cost(pert, v, edges, w, u, alpha, gamma) > c0


def test_stiffness_counts_each_edge_once():
    v, f = _sphere()
    from meshreg.geometry import unique_edges

    edges = unique_edges(f)
    s = nicp.stiffness_matrix(edges, len(v), 1.0)
    # diagonal entry of a vertex's first affine row = its degree (each edge once)
    deg = np.bincount(edges.ravel(), minlength=len(v))
    np.testing.assert_allclose(s.diagonal()[::4], deg)
    assert len(edges) == 3 * len(f) // 2


def test_identity_when_target_is_template():
    v, f = _sphere()
    from meshreg.geometry import unique_edges, vertex_normals

    solver = nicp.NicpSolver(v, f, unique_edges(f), 1.0)
    tgt = nicp.NicpTarget(v.copy(), vertex_normals(v, f), np.zeros(len(v), bool))
    opts = nicp.NicpOptions(stiffness=(10.0, 1.0), reverse_weight=0.0)
    x, hist = solver.run(tgt, opts)
    np.testing.assert_allclose(nicp.apply_affines(v, x), v, atol=1e-6)
    assert hist[-1]["inlier_share"] == 1.0


def test_recovers_affine_deformation():
    """A globally affine target is reached exactly: the stiffness term costs nothing."""
    v, f = _sphere()
    from meshreg.geometry import unique_edges, vertex_normals

    a = np.array([[1.1, 0.05, 0], [0, 0.9, 0.02], [0.01, 0, 1.05]])
    tv = v @ a.T + [0.02, -0.01, 0.03]
    dense = trimesh.Trimesh(tv, f).subdivide().subdivide()
    tgt = nicp.NicpTarget(np.asarray(dense.vertices), np.asarray(dense.vertex_normals), np.zeros(len(dense.vertices), bool))
    solver = nicp.NicpSolver(v, f, unique_edges(f), 1.0)
    x, _ = solver.run(tgt, nicp.NicpOptions(stiffness=(50.0, 20.0, 10.0, 5.0), max_inner=15, reverse_weight=0.0, max_distance=0.5))
    err = np.linalg.norm(nicp.apply_affines(v, x) - tv, axis=1)
    assert err.max() < 0.02


def test_edges_and_border_match_a_slow_reference(rng):
    """unique_edges and boundary_vertices (int64 edge keys) against sets of edges built face by face,
    on an open mesh (a sphere with faces removed) with an unused vertex and int32 faces."""
    from meshreg.geometry import boundary_vertices, unique_edges

    _, f = _sphere()
    f = f[rng.permutation(len(f))[: len(f) - 12]].astype(np.int32)
    uses = {}
    for tri in f:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            key = (min(a, b), max(a, b))
            uses[key] = uses.get(key, 0) + 1
    np.testing.assert_array_equal(unique_edges(f), np.array(sorted(uses)))
    n = int(f.max()) + 2  # one vertex no face uses
    expected = np.zeros(n, bool)
    for (a, b), count in uses.items():
        if count == 1:
            expected[[a, b]] = True
    got = boundary_vertices(f, n)
    assert expected.any() and not expected[-1]
    np.testing.assert_array_equal(got, expected)


def test_smoothed_vertex_normals_keep_the_side_of_a_noisy_fine_mesh(rng):
    """A unit sphere's fine mesh (edges ~2 cm) under vertex noise as large as its edges: many of its faces'
    normals point inward, its smoothed vertex normals (``geometry.smoothed_vertex_normals``) all out; with
    no rings they are the plain area-weighted vertex normals."""
    from meshreg.geometry import face_normals, smoothed_vertex_normals, vertex_normals

    s = trimesh.creation.icosphere(subdivisions=6)
    v, f = np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)
    v = v + rng.normal(size=v.shape) * 0.012
    inward = (np.einsum("nd,nd->n", face_normals(v, f), v[f].mean(1)) < 0).mean()
    assert inward > 0.05
    out = np.einsum("nd,nd->n", smoothed_vertex_normals(v, f, 24), v)
    assert (out > 0).mean() > 0.999
    np.testing.assert_allclose(smoothed_vertex_normals(v, f, 0), vertex_normals(v, f), atol=1e-12)
