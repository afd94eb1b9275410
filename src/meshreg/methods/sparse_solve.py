"""Sparse SPD solves for the NICP normal equations.

The matrix of every NICP iteration has the same sparsity pattern (stiffness graph plus 4x4
diagonal blocks); only its values change. QDLDL (a small LDL^T wheel from the OSQP project)
orders and analyses that pattern once (AMD + elimination tree) and then refactors numerically
in each iteration (``Solver.update``). Measured on the decimated Anny template (14k unknowns):
0.025 s per refactor + solve, against 0.115 s for a fresh CHOLMOD factorisation via cholespy.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class FixedPatternSystem:
    """A = alpha^2 S + blockdiag(4x4 blocks), assembled into one upper-triangular CSC pattern.

    S: (n, n) symmetric sparse (n = 4 V). The pattern, the positions of S's entries and of each
    block entry in it, and the symbolic factorisation are computed once.
    """

    def __init__(self, stiffness: sp.spmatrix, n_vertices: int):
        n = 4 * n_vertices
        s = sp.triu(stiffness).tocsc()
        vk = np.arange(n_vertices)[:, None, None] * 4
        rows = np.broadcast_to(vk + np.arange(4)[None, :, None], (n_vertices, 4, 4)).ravel()
        cols = np.broadcast_to(vk + np.arange(4)[None, None, :], (n_vertices, 4, 4)).ravel()
        up = rows <= cols  # the 10 upper entries of each block
        block = sp.csc_matrix((np.ones(up.sum()), (rows[up], cols[up])), shape=(n, n))
        pattern = (abs(s) + block).tocsc()
        pattern.sort_indices()
        self.indptr, self.indices, self.n = pattern.indptr, pattern.indices, n
        lookup = sp.csc_matrix((np.arange(1, pattern.nnz + 1, dtype=np.float64), pattern.indices, pattern.indptr), shape=(n, n))
        mc = s.tocoo()
        self.s_data = np.zeros(pattern.nnz)
        np.add.at(self.s_data, np.asarray(lookup[mc.row, mc.col]).ravel().astype(np.int64) - 1, mc.data)
        # each of the V x 16 block entries, by its upper-triangle position in the data array
        r, c = np.minimum(rows, cols), np.maximum(rows, cols)
        self.block_pos = (np.asarray(lookup[r, c]).ravel() - 1).astype(np.int64)
        self.block_scale = np.where(rows == cols, 1.0, 0.5)  # (r, c) and (c, r) land on one entry
        self._solver = None

    def matrix(self, alpha2: float, blocks: np.ndarray) -> sp.csc_matrix:
        """The upper triangle of A as CSC (n, n)."""
        data = alpha2 * self.s_data
        np.add.at(data, self.block_pos, blocks.ravel() * self.block_scale)
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))

    def solve(self, alpha2: float, blocks: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve (alpha2 S + blockdiag(blocks)) X = rhs. blocks: (V, 4, 4) symmetric; rhs: (n, 3)."""
        import qdldl

        a = self.matrix(alpha2, blocks)
        if self._solver is None:
            self._solver = qdldl.Solver(a, upper=True)
        else:
            self._solver.update(a, upper=True)
        rhs = np.asarray(rhs, np.float64)
        return np.stack([self._solver.solve(np.ascontiguousarray(rhs[:, k])) for k in range(rhs.shape[1])], axis=1)


def dense_solve(alpha2: float, stiffness: sp.spmatrix, blocks: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The same system with a dense solve: the slow reference for tests."""
    a = alpha2 * stiffness.toarray()
    for k, b in enumerate(blocks):
        a[4 * k : 4 * k + 4, 4 * k : 4 * k + 4] += b
    return np.linalg.solve(a, rhs)
