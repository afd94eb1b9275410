"""Graph convolutions on a mesh graph (issue 4), in a few lines of sparse torch.

A layer is Kipf & Welling's X' = A_hat X W + b with A_hat = D^-1/2 (A + I) D^-1/2, the normalised
adjacency with self loops. A batch holds several shapes of one topology: x (B, V, C) shares one
sparse (V, V) matrix. torch-geometric is not needed for this: one sparse matmul per layer.
"""
from __future__ import annotations

import torch


def normalised_adjacency(edges: torch.Tensor, n_vertices: int, dtype=torch.float32) -> torch.Tensor:
    """Sparse (V, V) D^-1/2 (A + I) D^-1/2 from undirected edges (E, 2)."""
    loops = torch.arange(n_vertices)
    i = torch.cat([edges[:, 0], edges[:, 1], loops])
    j = torch.cat([edges[:, 1], edges[:, 0], loops])
    deg = torch.zeros(n_vertices, dtype=dtype).index_add(0, i, torch.ones(len(i), dtype=dtype))
    w = deg[i].rsqrt() * deg[j].rsqrt()
    return torch.sparse_coo_tensor(torch.stack([i, j]), w, (n_vertices, n_vertices), check_invariants=False).coalesce()


def propagate(adj: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """A_hat x for x (V, C) or (B, V, C)."""
    if x.dim() == 2:
        return torch.sparse.mm(adj, x)
    b, v, c = x.shape
    return torch.sparse.mm(adj, x.permute(1, 0, 2).reshape(v, b * c)).reshape(v, b, c).permute(1, 0, 2)


class GraphConv(torch.nn.Module):
    """(B, V, C_in) or (V, C_in) -> same with C_out: A_hat X W + b."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.linear = torch.nn.Linear(c_in, c_out)

    def forward(self, x, adj):
        return propagate(adj, self.linear(x))


class GCN(torch.nn.Module):
    """The thesis' model as the baseline: ``layers`` graph convolutions (ReLU between) then a fully
    connected layer per vertex. (B, V, c_in) -> (B, V, c_out). ``residual``: each layer after the
    first adds its input (x + relu(conv(x))), so deep stacks widen the receptive field and train."""

    def __init__(self, c_in: int = 3, c_out: int = 3, hidden: int = 64, layers: int = 5, residual: bool = False):
        super().__init__()
        dims = [c_in] + [hidden] * layers
        self.convs = torch.nn.ModuleList(GraphConv(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.fc = torch.nn.Linear(hidden, c_out)
        self.residual = residual

    def forward(self, x, adj):
        for k, conv in enumerate(self.convs):
            y = torch.relu(conv(x, adj))
            x = x + y if self.residual and k > 0 else y
        return self.fc(x)
