"""Geometric losses on meshes and point sets, in torch, shared by the whole project (issue 4).

All take float32 or float64 tensors and are differentiable in the vertex positions. Shapes:
vertices (V, 3), faces (F, 3) int64, edges (E, 2) int64, points (P, 3). Each returns a scalar
(0-dim tensor) that is a mean, so it does not grow with the mesh size. Distances are in the
inputs' units, squared where the name says so. The tests check each one against a slow
per-element reference, gradients included (tests/test_losses.py).
"""
from __future__ import annotations

import torch


def _nearest(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared distance (P,) and index (P,) of each x's nearest y (a k-d tree; not differentiable:
    the losses gather y at the index, so their gradients flow through the positions)."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(y.detach().cpu().numpy()).query(x.detach().cpu().numpy())
    return torch.as_tensor(d, dtype=x.dtype) ** 2, torch.as_tensor(i, dtype=torch.int64)


def chamfer(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Chamfer both ways: (mean squared distance of x (P, 3) to y (Q, 3), of y to x)."""
    i, j = _nearest(x, y)[1], _nearest(y, x)[1]
    return ((x - y[i]) ** 2).sum(-1).mean(), ((y - x[j]) ** 2).sum(-1).mean()


def face_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(F, 3) unit face normals (zero-area faces get a zero normal, with finite gradients)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    n = torch.linalg.cross(b - a, c - a)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(V, 3) unit vertex normals, area-weighted means of the incident faces' normals."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    n = torch.linalg.cross(b - a, c - a)
    acc = torch.zeros_like(vertices).index_add(0, faces.reshape(-1), n.repeat_interleave(3, 0))
    return acc / acc.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def face_pairs(faces: torch.Tensor) -> torch.Tensor:
    """(K, 2) indices of faces sharing an edge (each interior manifold edge once)."""
    f = faces
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).sort(dim=1).values
    owner = torch.arange(len(f)).repeat(3)
    key = e[:, 0] * (int(f.max()) + 1) + e[:, 1]
    order = torch.argsort(key, stable=True)
    k, o = key[order], owner[order]
    same = k[1:] == k[:-1]
    return torch.stack([o[:-1][same], o[1:][same]], dim=1)


def normal_consistency(vertices: torch.Tensor, faces: torch.Tensor, pairs: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of 1 - cos(angle) between the normals of faces sharing an edge: 0 when flat."""
    pairs = face_pairs(faces) if pairs is None else pairs
    n = face_normals(vertices, faces)
    return (1 - (n[pairs[:, 0]] * n[pairs[:, 1]]).sum(-1)).mean()


def edge_lengths(vertices: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """(E,) lengths (finite gradients at zero length)."""
    d = vertices[edges[:, 0]] - vertices[edges[:, 1]]
    return ((d ** 2).sum(-1) + 1e-20).sqrt()


def edge_preservation(vertices: torch.Tensor, rest: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Mean squared change of edge length from the rest vertices (V, 3)."""
    return ((edge_lengths(vertices, edges) - edge_lengths(rest, edges)) ** 2).mean()


def edge_uniformity(vertices: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Standard deviation of the edge lengths (the thesis' edge similarity)."""
    return edge_lengths(vertices, edges).std(unbiased=False)


def vertex_regulariser(vertices: torch.Tensor, rest: torch.Tensor) -> torch.Tensor:
    """Mean squared displacement from the rest vertices (V, 3)."""
    return ((vertices - rest) ** 2).sum(-1).mean()


def body_distance(garment: torch.Tensor, body: torch.Tensor, target: float = 0.0) -> torch.Tensor:
    """Mean of (distance to the nearest body point - target)^2 over garment vertices (V, 3);
    body (Q, 3) points. target = 0 pulls onto the body; > 0 holds the garment at that offset."""
    i = _nearest(garment, body)[1]
    return (((garment - body[i]) ** 2).sum(-1).add(1e-20).sqrt() - target).pow(2).mean()


def penetration_depth(points: torch.Tensor, body: torch.Tensor, body_normals: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """(P,) how far each point (P, 3) is inside the body: max(0, margin - (x - b) . n_b) with b the
    nearest body vertex (Q, 3) and n_b its outward unit normal (Q, 3)."""
    i = _nearest(points, body)[1]
    return torch.relu(margin - ((points - body[i]) * body_normals[i]).sum(-1))


def collision(points: torch.Tensor, body: torch.Tensor, body_normals: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """Mean squared penetration depth of points (P, 3) into the body (see penetration_depth)."""
    return penetration_depth(points, body, body_normals, margin).pow(2).mean()


def graph_smoothness(values: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Mean over edges of ||u_i - u_j||^2 of per-vertex values (V, C): for registration vectors,
    neighbours should move alike (the thesis' registration-vector similarity)."""
    return ((values[edges[:, 0]] - values[edges[:, 1]]) ** 2).sum(-1).mean()


def laplacian(vertices: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Mean squared norm of the uniform Laplacian: ||x_i - mean of its neighbours||^2."""
    n = len(vertices)
    i = torch.cat([edges[:, 0], edges[:, 1]])
    j = torch.cat([edges[:, 1], edges[:, 0]])
    deg = torch.zeros(n, dtype=vertices.dtype).index_add(0, i, torch.ones(len(i), dtype=vertices.dtype))
    nb = torch.zeros_like(vertices).index_add(0, i, vertices[j]) / deg.clamp_min(1)[:, None]
    lap = torch.where(deg[:, None] > 0, vertices - nb, torch.zeros_like(vertices))
    return (lap ** 2).sum(-1).mean()


def mesh_edges(faces: torch.Tensor) -> torch.Tensor:
    """(E, 2) unique undirected edges of faces (F, 3), i < j."""
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).sort(dim=1).values
    return torch.unique(e, dim=0)
