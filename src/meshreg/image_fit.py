"""Snap single-image LVD's vertices onto the mask's silhouette (issue 9).

LVD's body is close to the mask but not on it: a hand a few pixels off, a leg a little short. As
NICP refines the scan LVD's output onto the scan, this step refines the image LVD's output onto the
mask, in the image plane (depth, which the mask cannot see, is kept). Each round:

- every vertex that projects outside the mask is pulled to the nearest mask pixel;
- every mask pixel that no triangle covers pulls its nearest projected vertex toward it;
- "to" means to within ``TOLERANCE_PX`` of the pixel's centre (a mask pixel stands for the area
  around its centre), so a body already on its mask stays;
- each pixel pulls with one weight, whether one vertex or ten project into it;
- both with robust (Cauchy, IRLS) weights, so a mask error far from the body (a missing part, a
  hole) pulls little;
- the (u, v) displacements d (V, 2) solve one sparse least squares,
  ``min sum_i w_i |p_i + d_i - t_i|^2 + smooth |L d|^2 + hold |d|^2`` (L the mesh's graph
  Laplacian), so the body moves as smooth pieces, not vertex by vertex.

Coordinates: the normalised camera frame of :mod:`meshreg.methods.lvd.image` ((u, v) in [-1, 1],
v up, d depth) and a framed (R, R) mask (:func:`meshreg.image_infer.frame_mask`).
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


TOLERANCE_PX = 0.71  # px: a vertex this close to a mask pixel's centre is on the mask (half its diagonal)


@dataclasses.dataclass
class SnapOptions:
    """rounds: ICP rounds; sigma_px: robust scale in pixels of a 128-pixel framing; smooth:
    Laplacian weight; hold: pull toward no displacement."""

    rounds: int = 4
    sigma_px: float = 2.0
    smooth: float = 20.0
    hold: float = 1e-3

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def to_pixels(uv: np.ndarray, res: int) -> np.ndarray:
    """(V, 2) normalised (u, v) -> (col, row) pixel coordinates of a res x res framed mask."""
    return np.stack([(uv[:, 0] + 1) / 2 * res, (1 - uv[:, 1]) / 2 * res], 1)


def silhouette_iou(pixels: np.ndarray, depth: np.ndarray, faces: np.ndarray, mask: np.ndarray) -> tuple[float, np.ndarray]:
    """IoU of the mesh at pixels (V, 2) (depth (V,) orders the triangles) with a (H, W) bool mask,
    and the mesh's own (H, W) mask."""
    from meshreg.image_render import rasterise

    proj = rasterise(pixels, depth, faces, mask.shape).mask
    return float((proj & mask).sum() / max(1, (proj | mask).sum())), proj


@functools.lru_cache(maxsize=4)
def _regulariser(n: int, faces_bytes: bytes, shape: tuple, smooth: float, hold: float):
    """Upper triangle (CSC, sorted) of smooth L^T L + hold I and the data positions of its diagonal.

    The normal matrix keeps this pattern (the diagonal is always there) and the weights change only
    its diagonal, so it is ordered and analysed once and refactored numerically in each round."""
    import scipy.sparse as sp

    from meshreg.geometry import uniform_laplacian

    lap = uniform_laplacian(n, np.frombuffer(faces_bytes, np.int64).reshape(shape))
    reg = sp.triu(smooth * (lap.T @ lap) + hold * sp.eye(n)).tocsc()
    reg.sort_indices()
    cols = np.repeat(np.arange(n), np.diff(reg.indptr))  # the column of each stored entry
    diag = np.flatnonzero(reg.indices == cols)
    if len(diag) != n:
        raise ValueError("the snap needs hold > 0 (a full diagonal)")
    return reg, diag


def snap_to_silhouette(x: np.ndarray, faces: np.ndarray, mask: np.ndarray, opts: SnapOptions | None = None):
    """LVD's normalised vertices x (V, 3) moved in (u, v) onto a framed (R, R) bool mask.

    Returns (vertices (V, 3), history: per round the IoU before it and the pulled counts).
    """
    import qdldl
    import scipy.sparse as sp

    opts = opts or SnapOptions()
    res = mask.shape[0]
    inside = np.asarray(mask, bool)
    _, (near_r, near_c) = ndimage.distance_transform_edt(~inside, return_indices=True)
    n = len(x)
    faces = np.ascontiguousarray(faces, np.int64)
    reg, diag_pos = _regulariser(n, faces.tobytes(), faces.shape, opts.smooth, opts.hold)
    solver = None
    base = to_pixels(x[:, :2], res)
    d = np.zeros((n, 2))
    history = []
    for r in range(opts.rounds + 1):
        p = base + d
        iou, proj = silhouette_iou(p, -x[:, 2], faces, inside)
        if r == opts.rounds:
            history.append({"round": r, "iou": iou})
            break
        # vertices outside the mask -> nearest mask pixel centre
        ci, ri = np.clip(p[:, 0].astype(int), 0, res - 1), np.clip(p[:, 1].astype(int), 0, res - 1)
        off = ~inside[ri, ci] | (p[:, 0] < 0) | (p[:, 1] < 0) | (p[:, 0] >= res) | (p[:, 1] >= res)
        out = np.flatnonzero(off)
        t_out = np.stack([near_c[ri[out], ci[out]], near_r[ri[out], ci[out]]], 1) + 0.5
        # uncovered mask pixels -> their nearest projected vertex
        rows, cols = np.nonzero(inside & ~proj)
        q = np.stack([cols, rows], 1) + 0.5
        near = cKDTree(p).query(q, workers=1)[1] if len(q) else np.zeros(0, int)
        ids = np.r_[out, near]
        tgt = np.r_[t_out, q] if len(q) else t_out
        gap = p[ids] - tgt
        dist = np.linalg.norm(gap, axis=1)
        tgt = tgt + gap * (np.minimum(dist, TOLERANCE_PX) / np.maximum(dist, 1e-12))[:, None]
        res2 = np.square(np.maximum(dist - TOLERANCE_PX, 0.0))
        unit = res / 128.0  # pixels of this framing per pixel of a 128 one
        w = 1.0 / (1.0 + res2 / (opts.sigma_px * unit) ** 2)
        cell = ri[out] * res + ci[out]  # the outside vertices of one pixel share one pixel's weight
        w[: len(out)] /= np.bincount(cell, minlength=res * res)[cell]
        wsum = np.bincount(ids, w, n)
        wt = np.stack([np.bincount(ids, w * tgt[:, k], n) for k in range(2)], 1)
        history.append({"round": r, "iou": iou, "outside": len(out), "uncovered": len(q)})
        if not len(ids):
            break
        data = reg.data.copy()
        data[diag_pos] += wsum
        a = sp.csc_matrix((data, reg.indices, reg.indptr), shape=(n, n))
        if solver is None:
            solver = qdldl.Solver(a, upper=True)
        else:
            solver.update(a, upper=True)
        # min sum w |base + d - t|^2 + reg(d): (W + R) d = sum w t - W base
        rhs = wt - wsum[:, None] * base
        d = np.stack([solver.solve(np.ascontiguousarray(rhs[:, k])) for k in range(2)], 1)
    out_x = x.copy()
    uv = base + d
    out_x[:, 0] = uv[:, 0] / res * 2 - 1
    out_x[:, 1] = 1 - uv[:, 1] / res * 2
    return out_x, history
