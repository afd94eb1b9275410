"""Optimal-step non-rigid ICP (Amberg, Romdhani, Vetter, CVPR 2007).

Unknowns: one 3x4 affine per template vertex, stacked as X (4V, 3). Cost at stiffness alpha:

    sum_i w_i |[v_i, 1] X_i - u_i|^2 + alpha^2 sum_(i,j) |G (X_i - X_j)|_F^2 + beta^2 sum_l |[v_l, 1] X_l - p_l|^2

with G = diag(1, 1, 1, gamma), each undirected edge counted once. The outer loop lowers alpha;
at each alpha the inner loop re-matches and re-solves until X stops changing.
Correspondences u_i: closest target point (point-to-plane in the later stages), weight 0
when too far, when the normals disagree, when the match lies on the target's border, and
target-to-template matches add pull into regions the template has not reached.
Coordinates are divided by the template size inside, so the options are unit-free.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from meshreg import geometry
from meshreg.methods.sparse_solve import FixedPatternSystem


@dataclasses.dataclass
class NicpOptions:
    """Settings of optimal-step NICP (distances are fractions of the template size)."""

    stiffness: tuple = (50.0, 25.0, 12.0, 6.0, 3.0, 1.5, 0.8)  # decreasing alpha
    max_inner: int = 3  # iterations per stiffness level (at most)
    final_inner: int = 5  # ... and at the last level, which settles the fit
    tol: float = 2e-4  # RMS change of X that ends an inner loop
    gamma: float = 1.0  # weight of the translation column in G
    max_distance: float = 0.2  # absolute cap on a match distance (fraction of size)
    distance_factor: float = 5.0  # ... and at most this times the median match distance
    max_normal_angle_deg: float = 60.0
    reverse_weight: float = 0.1  # weight of target->template matches (0: off)
    reverse_points: int = 12_000  # target points that search their closest vertex (a fixed subset)
    landmark_weight: float = 3.0  # beta at the first stiffness
    landmark_decay: bool = False  # True: beta falls with alpha (Amberg); measured worse on posed bodies
    point_to_plane_from: int = 3  # stiffness level from which matches slide on the tangent plane
    working_vertices: int = 2500  # decimate larger templates for the solve
    refine_full: int = 1  # final iterations at full resolution
    shape_prior: bool = True  # Anny template: fit the phenotype before NICP
    prior_free_scale: bool = True  # let a global scale absorb size in the phenotype fit

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class NicpTarget:
    """Target arrays in the same frame as the template. points/normals (N, 3); border (N,)."""

    points: np.ndarray
    normals: np.ndarray
    border: np.ndarray

    def __post_init__(self):
        self.tree = cKDTree(self.points)
        self._subsets = {}

    def subset(self, count: int) -> np.ndarray:
        """Indices (<= count,) of an evenly spread, fixed subset of the points."""
        if count not in self._subsets:
            step = max(1, int(np.ceil(len(self.points) / count)))
            self._subsets[count] = np.arange(0, len(self.points), step)
        return self._subsets[count]


def incidence(edges: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """(E, V) node-arc incidence matrix: row e has -1 at edges[e, 0] and +1 at edges[e, 1]."""
    e = len(edges)
    rows = np.r_[np.arange(e), np.arange(e)]
    cols = np.r_[edges[:, 0], edges[:, 1]]
    vals = np.r_[-np.ones(e), np.ones(e)]
    return sp.csr_matrix((vals, (rows, cols)), shape=(e, n_vertices))


def stiffness_matrix(edges: np.ndarray, n_vertices: int, gamma: float) -> sp.csr_matrix:
    """(4V, 4V) (M kron G)^T (M kron G)."""
    mg = sp.kron(incidence(edges, n_vertices), sp.diags([1.0, 1.0, 1.0, gamma])).tocsr()
    return (mg.T @ mg).tocsr()


def data_blocks(vertices: np.ndarray, weights: np.ndarray, targets: np.ndarray):
    """Per-vertex 4x4 blocks w d d^T (V, 4, 4) and right-hand side w d u^T (4V, 3)."""
    d = np.c_[vertices, np.ones(len(vertices))]  # (V, 4)
    blocks = weights[:, None, None] * d[:, :, None] * d[:, None, :]
    rhs = (weights[:, None, None] * d[:, :, None] * targets[:, None, :]).reshape(-1, 3)
    return blocks, rhs


def apply_affines(vertices: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Deformed positions (V, 3) from affines X (4V, 3)."""
    return np.einsum("vk,vkd->vd", np.c_[vertices, np.ones(len(vertices))], x.reshape(-1, 4, 3))


def identity_affines(n_vertices: int) -> np.ndarray:
    return np.tile(np.r_[np.eye(3), np.zeros((1, 3))], (n_vertices, 1))


def match_radius(dist: np.ndarray, opts: NicpOptions, adaptive: bool = True) -> float:
    """Largest trusted match distance: ``max_distance``, and if ``adaptive`` at most
    ``distance_factor`` times the median of the current distances (V,)."""
    if not adaptive:
        return opts.max_distance
    return min(opts.max_distance, opts.distance_factor * max(np.median(dist), 1e-3))


def closest_matches(x, faces, target: NicpTarget, opts: NicpOptions, adaptive: bool = True):
    """Closest target point of each vertex x (V, 3) and whether to trust it.

    A match is rejected when farther than ``max_distance`` (and, if ``adaptive``, than
    ``distance_factor`` times the median match distance), when it lies on the target's
    border, or when the normals differ by more than ``max_normal_angle_deg``.
    Returns ok (V,) bool, distance (V,), target index (V,), vertex normals (V, 3).
    """
    dist, j = target.tree.query(x)
    nx = geometry.vertex_normals(x, faces)
    cos = np.einsum("vd,vd->v", nx, target.normals[j])
    dmax = match_radius(dist, opts, adaptive)
    ok = (dist < dmax) & ~target.border[j] & (cos > np.cos(np.deg2rad(opts.max_normal_angle_deg)))
    return ok, dist, j, nx


class NicpSolver:
    """Topology-fixed state of NICP for one (working) template: the stiffness pattern."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, edges: np.ndarray, gamma: float):
        self.vertices = vertices
        self.faces = faces
        self.edges = edges
        self.stiffness = stiffness_matrix(edges, len(vertices), gamma)
        self.system = FixedPatternSystem(self.stiffness, len(vertices))

    def match(self, x, target: NicpTarget, opts: NicpOptions, plane: bool):
        """Weights (V,), targets (V, 3), match index (V,), distance (V,) for positions x (V, 3)."""
        ok, dist, j, nx = closest_matches(x, self.faces, target, opts, adaptive=True)
        dmax = match_radius(dist, opts)
        u = target.points[j].copy()
        if plane:
            n = target.normals[j]
            u = x - np.einsum("vd,vd->v", x - u, n)[:, None] * n
        w = ok.astype(np.float64)
        if opts.reverse_weight > 0:
            # every target point (of a fixed subset of at most reverse_points) pulls its closest vertex
            sub = target.subset(opts.reverse_points)
            dr, jr = cKDTree(x).query(target.points[sub], workers=-1)
            cr = np.einsum("nd,nd->n", nx[jr], target.normals[sub])
            okr = (dr < dmax) & (cr > np.cos(np.deg2rad(opts.max_normal_angle_deg))) & ~target.border[sub]
            jr, pr = jr[okr], target.points[sub][okr]
            # normalise so the reverse term weighs about reverse_weight per vertex overall
            wr = opts.reverse_weight * len(x) / max(len(jr), 1)
            cnt = np.bincount(jr, minlength=len(x)) * wr
            acc = np.zeros_like(x)
            np.add.at(acc, jr, pr * wr)
            u = np.where((w + cnt)[:, None] > 0, (w[:, None] * u + acc) / np.maximum(w + cnt, 1e-12)[:, None], u)
            w = w + cnt
        return w, u, np.where(ok, j, -1), dist

    def run(self, target: NicpTarget, opts: NicpOptions, x0=None, landmarks=None, progress=None, levels=None):
        """Run the stiffness schedule. Returns (X (4V, 3), history list).

        landmarks: (idx (L,), points (L, 3)) in the working template's vertex order.
        """
        v = self.vertices
        x_aff = identity_affines(len(v)) if x0 is None else x0.copy()
        history = []
        schedule = list(opts.stiffness if levels is None else levels)
        for level, alpha in enumerate(schedule):
            decay = alpha / schedule[0] if opts.landmark_decay else 1.0
            beta = opts.landmark_weight * decay if landmarks is not None else 0.0
            n_inner = opts.final_inner if level == len(schedule) - 1 and levels is None else opts.max_inner
            for inner in range(n_inner):
                t0 = time.perf_counter()
                pos = apply_affines(v, x_aff)
                plane = level >= opts.point_to_plane_from
                w, u, j, dist = self.match(pos, target, opts, plane)
                blocks, rhs = data_blocks(v, w, u)
                if landmarks is not None and beta > 0:
                    lb, lr = data_blocks(v[landmarks[0]], np.full(len(landmarks[0]), beta**2 * len(v) / len(landmarks[0])), landmarks[1])
                    np.add.at(blocks, landmarks[0], lb)
                    rhs = rhs.reshape(-1, 4, 3)
                    np.add.at(rhs, landmarks[0], lr.reshape(-1, 4, 3))
                    rhs = rhs.reshape(-1, 3)
                # a tiny pull to the current affines keeps every block positive definite,
                # also on components (eyes) that found no match
                eps = 1e-6
                blocks = blocks + eps * np.eye(4)[None]
                rhs = rhs + eps * x_aff
                new = self.system.solve(alpha**2, blocks, rhs)
                change = float(np.sqrt(np.mean((new - x_aff) ** 2)))
                x_aff = new
                history.append(
                    {
                        "stiffness": float(alpha),
                        "inner": inner,
                        "mean_distance": float(np.mean(dist)),
                        "inlier_share": float(np.mean(j >= 0)),
                        "change": change,
                        "seconds": round(time.perf_counter() - t0, 4),
                    }
                )
                if progress is not None:
                    progress(level, inner, history[-1])
                if change < opts.tol:
                    break
        return x_aff, history
