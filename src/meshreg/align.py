"""Similarity pre-alignment of a template to a target: landmarks, or a search over facing.

All in the canonical frame (metres, z up). A similarity is (s, R, t): x -> s R x + t.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree


@dataclasses.dataclass
class Similarity:
    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, x: np.ndarray) -> np.ndarray:
        return self.scale * x @ self.rotation.T + self.translation

    def as_dict(self) -> dict:
        yaw = float(np.rad2deg(np.arctan2(self.rotation[1, 0], self.rotation[0, 0])))
        return {"scale": float(self.scale), "yaw_deg": yaw, "translation": self.translation.tolist()}


def umeyama(src: np.ndarray, dst: np.ndarray, weights=None, with_scale=True) -> Similarity:
    """Least-squares similarity taking src (K, 3) onto dst (K, 3) (Umeyama 1991)."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    cov = (b * w[:, None]).T @ a
    u, sig, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[2] = -1
    rot = u @ np.diag(d) @ vt
    var = (w * (a**2).sum(1)).sum()
    s = float((sig * d).sum() / var) if with_scale and var > 0 else 1.0
    return Similarity(s, rot, mu_d - s * rot @ mu_s)


def yaw_matrix(deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def two_way_matches(x, tgt, tgt_tree, keep: float = 0.9):
    """Trimmed closest points both ways between x (S, 3) and tgt (T, 3).

    Returns (fwd, rev): fwd = (kept x indices, their tgt indices, distances (S,)),
    rev = (kept tgt indices, their x indices).
    """
    d1, j1 = tgt_tree.query(x)
    d2, j2 = cKDTree(x).query(tgt)
    k1 = np.flatnonzero(d1 <= np.quantile(d1, keep))
    k2 = np.flatnonzero(d2 <= np.quantile(d2, keep))
    return (k1, j1[k1], d1), (k2, j2[k2])


def icp_similarity(src, tgt, tgt_tree, init: Similarity, iters: int = 20, scale_range=(0.4, 1.8), src_tree=None):
    """Symmetric, trimmed similarity ICP from ``init``. Returns (Similarity, score).

    score: mean of the trimmed closest distances both ways (lower is better).
    """
    sim = init
    for _ in range(iters):
        (f_src, f_tgt, _), (r_tgt, r_src) = two_way_matches(sim.apply(src), tgt, tgt_tree)
        a = np.vstack([src[f_src], src[r_src]])
        b = np.vstack([tgt[f_tgt], tgt[r_tgt]])
        new = umeyama(a, b)
        new.scale = float(np.clip(new.scale, *scale_range))
        new.translation = b.mean(0) - new.scale * new.rotation @ a.mean(0)
        sim = new
    x = sim.apply(src)
    d1, _ = tgt_tree.query(x)
    d2, _ = cKDTree(x).query(tgt)
    score = float(np.mean(np.sort(d1)[: int(0.9 * len(d1))]) + np.mean(np.sort(d2)[: int(0.9 * len(d2))]))
    return sim, score


def prealign(template_vertices, target_points, landmarks=None, n_yaw: int = 8, rng=None) -> tuple[Similarity, dict]:
    """A similarity placing the template on the target.

    template_vertices: (V, 3); target_points: (N, 3); landmarks: (idx (L,), points (L, 3)) or None.
    With >= 3 landmarks: Umeyama on them. Otherwise ``n_yaw`` facings, each refined by ICP,
    the best kept by the symmetric trimmed distance.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    if landmarks is not None and len(landmarks[0]) >= 3:
        sim = umeyama(template_vertices[landmarks[0]], landmarks[1])
        return sim, {"mode": "landmarks", **sim.as_dict()}
    src = template_vertices[rng.choice(len(template_vertices), min(2500, len(template_vertices)), replace=False)]
    tgt = target_points[rng.choice(len(target_points), min(4000, len(target_points)), replace=False)]
    tree = cKDTree(tgt)
    # the facing search runs on a sparser half of both sets; the winner is refined on all of them
    s_src, s_tgt = src[::2], tgt[::2]
    s_tree = cKDTree(s_tgt)
    h_src = np.ptp(src[:, 2])
    h_tgt = np.ptp(tgt[:, 2])
    s0 = float(np.clip(h_tgt / h_src, 0.4, 1.8))
    results = []
    for k in range(n_yaw):
        yaw = 360.0 * k / n_yaw
        rot = yaw_matrix(yaw)
        if n_yaw > 1:  # a body: put the template's top where the target's top is (robust to missing feet)
            t = np.array([*(tgt[:, :2].mean(0) - s0 * (rot @ src.mean(0))[:2]), np.quantile(tgt[:, 2], 0.995) - s0 * np.quantile(src[:, 2], 0.995)])
            init = Similarity(s0, rot, t)
        else:  # a generic template in the scan's frame: centroids
            init = Similarity(1.0, rot, tgt.mean(0) - src.mean(0))
        sim, score = icp_similarity(s_src, s_tgt, s_tree, init, iters=6)
        results.append((score, yaw, sim))
    results.sort(key=lambda r: r[0])
    score, yaw, sim = results[0]
    sim, score = icp_similarity(src, tgt, tree, sim, iters=10)
    return sim, {"mode": "yaw-search", "scores": {f"{r[1]:.0f}": round(r[0], 5) for r in results}, **sim.as_dict()}
