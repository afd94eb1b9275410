"""Sparse SPD solves for the NICP normal equations.

cholespy (CHOLMOD inside, a wheel) factors in one call; it exposes no separate symbolic
step, so meshreg keeps the system small instead (a decimated working template) and
assembles the fixed-pattern matrix from cached index arrays without re-sorting.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class FixedPatternSystem:
    """A = alpha^2 S + blockdiag(4x4 blocks), assembled into one CSC pattern computed once.

    S: (n, n) symmetric sparse with all 4x4 diagonal blocks in its pattern.
    """

    def __init__(self, stiffness: sp.spmatrix, n_vertices: int):
        n = 4 * n_vertices
        s = stiffness.tocsc()
        bi = np.repeat(np.arange(n), 4)
        bj = (np.arange(n) // 4 * 4)[:, None] + np.arange(4)[None]
        block = sp.csc_matrix((np.ones(16 * n_vertices), (bi, bj.ravel())), shape=(n, n))
        pattern = (abs(s) + block).tocsc()
        pattern.sort_indices()
        self.indptr = pattern.indptr.astype(np.int32)
        self.indices = pattern.indices.astype(np.int32)
        self.n = n
        # lookup[r, c] = 1 + position of entry (r, c) in the pattern's data array
        lookup = sp.csc_matrix((np.arange(1, pattern.nnz + 1, dtype=np.float64), pattern.indices, pattern.indptr), shape=(n, n))
        mc = s.tocoo()
        self.s_data = np.zeros(pattern.nnz)
        np.add.at(self.s_data, np.asarray(lookup[mc.row, mc.col]).ravel().astype(np.int64) - 1, mc.data)
        # position of each block entry (vertex k, r, c) in the pattern's data array
        rows = (np.arange(n_vertices)[:, None, None] * 4 + np.arange(4)[None, :, None]).repeat(4, axis=2)
        cols = (np.arange(n_vertices)[:, None, None] * 4 + np.arange(4)[None, None, :]).repeat(4, axis=1)
        self.block_pos = (np.asarray(lookup[rows.ravel(), cols.ravel()]).ravel() - 1).astype(np.int64)

    def solve(self, alpha2: float, blocks: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve (alpha2 S + blockdiag(blocks)) X = rhs. blocks: (V, 4, 4); rhs: (4V, 3)."""
        import cholespy

        data = alpha2 * self.s_data
        data[self.block_pos] += blocks.ravel()
        solver = cholespy.CholeskySolverD(self.n, self.indptr, self.indices, data, cholespy.MatrixType.CSC)
        x = np.zeros_like(rhs, dtype=np.float64, order="C")
        solver.solve(np.ascontiguousarray(rhs, dtype=np.float64), x)
        return x


def dense_solve(alpha2: float, stiffness: sp.spmatrix, blocks: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The same system with a dense solve: the slow reference for tests."""
    a = alpha2 * stiffness.toarray()
    for k, b in enumerate(blocks):
        a[4 * k : 4 * k + 4, 4 * k : 4 * k + 4] += b
    return np.linalg.solve(a, rhs)
