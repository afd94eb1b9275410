"""The geometric loss library (issue 4), each against a slow per-element reference, in float32
and float64, with gradients compared and finite on degenerate input."""
import itertools

import numpy as np
import pytest
import torch

from meshreg import losses as L


def _mesh(dtype, seed=0):
    """A bumpy open grid mesh (25 vertices, 32 faces) and a second, displaced copy."""
    g = torch.Generator().manual_seed(seed)
    xs, ys = torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij")
    v = torch.stack([xs.ravel(), ys.ravel(), 0.3 * torch.rand(25, generator=g)], 1).to(dtype) * 0.1
    f = []
    for i, j in itertools.product(range(4), range(4)):
        a, b, c, d = i * 5 + j, i * 5 + j + 1, (i + 1) * 5 + j, (i + 1) * 5 + j + 1
        f += [[a, c, b], [b, c, d]]
    return v, torch.tensor(f), v + 0.01 * torch.randn(v.shape, generator=g, dtype=dtype)


def _ref_nearest(x, y):
    return [min(range(len(y)), key=lambda j: float(((x[i] - y[j]) ** 2).sum().detach())) for i in range(len(x))]


def _check(fn, ref, *inputs):
    """Values equal, and gradients w.r.t. the first input equal."""
    a = inputs[0].clone().requires_grad_(True)
    b = inputs[0].clone().requires_grad_(True)
    va, vb = fn(a, *inputs[1:]), ref(b, *inputs[1:])
    tol = 1e-5 if a.dtype == torch.float32 else 1e-10
    assert torch.allclose(va, vb, rtol=tol * 10, atol=tol), (va, vb)
    va.backward()
    vb.backward()
    assert torch.allclose(a.grad, b.grad, rtol=1e-3 if a.dtype == torch.float32 else 1e-8, atol=tol)


DTYPES = [torch.float32, torch.float64]


@pytest.mark.parametrize("dtype", DTYPES)
def test_chamfer_both_ways(dtype):
    x, y = torch.rand(30, 3, dtype=dtype), torch.rand(20, 3, dtype=dtype)

    def ref(x, y):
        jx, jy = _ref_nearest(x, y), _ref_nearest(y, x)
        return sum(((x[i] - y[jx[i]]) ** 2).sum() for i in range(len(x))) / len(x) + \
            sum(((y[i] - x[jy[i]]) ** 2).sum() for i in range(len(y))) / len(y)

    _check(lambda x, y: sum(L.chamfer(x, y)), ref, x, y)


@pytest.mark.parametrize("dtype", DTYPES)
def test_normal_consistency_and_normals(dtype):
    v, f, _ = _mesh(dtype)

    def ref(v, f):
        fl = f.tolist()
        total, count = 0.0, 0
        for p, q in itertools.combinations(range(len(fl)), 2):
            if len(set(fl[p]) & set(fl[q])) == 2:
                n = [torch.linalg.cross(v[t[1]] - v[t[0]], v[t[2]] - v[t[0]]) for t in (fl[p], fl[q])]
                total = total + 1 - (n[0] / n[0].norm() * n[1] / n[1].norm()).sum()
                count += 1
        return total / count

    _check(L.normal_consistency, ref, v, f)
    flat = v.clone()
    flat[:, 2] = 0
    assert L.normal_consistency(flat, f) < 1e-6
    assert torch.allclose(L.vertex_normals(flat, f), torch.tensor([0, 0, 1.0], dtype=dtype).expand(25, 3))


@pytest.mark.parametrize("dtype", DTYPES)
def test_edge_losses(dtype):
    v, f, v0 = _mesh(dtype)
    e = L.mesh_edges(f)
    assert len(e) == 4 * 5 * 2 + 16  # grid edges plus one diagonal per cell
    length = lambda v, i, j: ((v[i] - v[j]) ** 2).sum().sqrt()
    _check(lambda v, r, e: L.edge_preservation(v, r, e),
           lambda v, r, e: sum((length(v, i, j) - length(r, i, j)) ** 2 for i, j in e.tolist()) / len(e), v, v0, e)

    def ref_std(v, e):
        ls = [length(v, i, j) for i, j in e.tolist()]
        m = sum(ls) / len(ls)
        return (sum((x - m) ** 2 for x in ls) / len(ls)).sqrt()

    _check(L.edge_uniformity, ref_std, v, e)


@pytest.mark.parametrize("dtype", DTYPES)
def test_vertex_regulariser_smoothness_and_laplacian(dtype):
    v, f, v0 = _mesh(dtype)
    e = L.mesh_edges(f)
    _check(L.vertex_regulariser, lambda v, r: sum(((v[i] - r[i]) ** 2).sum() for i in range(len(v))) / len(v), v, v0)
    _check(L.graph_smoothness, lambda u, e: sum(((u[i] - u[j]) ** 2).sum() for i, j in e.tolist()) / len(e), v - v0, e)

    def ref_lap(v, e):
        nb = {i: [] for i in range(len(v))}
        for i, j in e.tolist():
            nb[i].append(j)
            nb[j].append(i)
        return sum(((v[i] - sum(v[j] for j in nb[i]) / len(nb[i])) ** 2).sum() for i in range(len(v))) / len(v)

    _check(L.laplacian, ref_lap, v, e)


@pytest.mark.parametrize("dtype", DTYPES)
def test_body_distance_and_collision(dtype):
    g = torch.Generator().manual_seed(3)
    body = torch.randn(200, 3, generator=g, dtype=dtype)
    body = body / body.norm(dim=1, keepdim=True)  # unit sphere, outward normals = positions
    x = torch.randn(50, 3, generator=g, dtype=dtype) * 0.8

    def ref_dist(x, b, target):
        j = _ref_nearest(x, b)
        return sum((((x[i] - b[j[i]]) ** 2).sum().sqrt() - target) ** 2 for i in range(len(x))) / len(x)

    _check(lambda x, b: L.body_distance(x, b, 0.05), lambda x, b: ref_dist(x, b, 0.05), x, body)

    def ref_col(x, b, n):
        j = _ref_nearest(x, b)
        return sum(torch.clamp(-((x[i] - b[j[i]]) * n[j[i]]).sum(), min=0) ** 2 for i in range(len(x))) / len(x)

    _check(L.collision, ref_col, x, body, body)
    depth = L.penetration_depth(torch.tensor([[0.0, 0, 0.5], [0, 0, 1.5]], dtype=dtype), body, body)
    assert depth[0] > 0.3 and depth[1] == 0


def test_gradients_are_finite_on_degenerate_input():
    v = torch.zeros(4, 3, requires_grad=True)  # every vertex at one point: zero-length edges, zero-area faces
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    e = L.mesh_edges(f)
    total = (L.normal_consistency(v, f) + L.edge_uniformity(v, e) + L.edge_preservation(v, v.detach() + 1, e)
             + L.laplacian(v, e) + sum(L.chamfer(v, v.detach())) + L.body_distance(v, v.detach())
             + L.collision(v, v.detach(), torch.zeros(4, 3)) + L.graph_smoothness(v, e))
    total.backward()
    assert torch.isfinite(total) and torch.isfinite(v.grad).all()
    assert torch.isfinite(L.vertex_normals(v, f)).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_graph_convolution_shapes_normalisation_and_gradients(dtype):
    from meshreg.gcn import GCN, GraphConv, normalised_adjacency, propagate

    v, f, _ = _mesh(dtype)
    e = L.mesh_edges(f)
    adj = normalised_adjacency(e, len(v), dtype)
    dense = torch.zeros(len(v), len(v), dtype=dtype)
    dense[e[:, 0], e[:, 1]] = dense[e[:, 1], e[:, 0]] = 1
    dense += torch.eye(len(v), dtype=dtype)
    dinv = dense.sum(1).rsqrt()
    assert torch.allclose(adj.to_dense(), dinv[:, None] * dense * dinv[None])
    x = torch.randn(2, len(v), 3, dtype=dtype, requires_grad=True)
    assert torch.allclose(propagate(adj, x)[1], adj.to_dense() @ x[1])  # batched = per shape
    net = GCN(3, 3, 16, 5).to(dtype)
    out = net(x, adj)
    assert out.shape == (2, 25, 3) and GraphConv(3, 7).to(dtype)(x[0], adj).shape == (25, 7)
    out.pow(2).sum().backward()
    assert torch.isfinite(x.grad).all() and all(torch.isfinite(p.grad).all() for p in net.parameters())
    deep = GCN(3, 3, 16, 8, residual=True).to(dtype)
    out = deep(x, adj)
    assert out.shape == (2, 25, 3)
    out.pow(2).sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in deep.parameters())
