"""Accuracy metrics against ground truth, in millimetres."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def v2v(pred: np.ndarray, gt: np.ndarray, unit_scale_m: float = 1.0, parts=None, part_names=()) -> dict:
    """Vertex-to-vertex error of pred (V, 3) against gt (V, 3), both in a unit of ``unit_scale_m`` metres."""
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ")
    e = np.linalg.norm(pred - gt, axis=1) * unit_scale_m * 1000.0
    out = {
        "v2v_mean_mm": float(e.mean()),
        "v2v_median_mm": float(np.median(e)),
        "v2v_p90_mm": float(np.quantile(e, 0.9)),
        "within_10mm": float((e <= 10).mean()),
        "within_20mm": float((e <= 20).mean()),
    }
    if parts is not None:
        out["v2v_part_mean_mm"] = {n: float(e[parts == k].mean()) for k, n in enumerate(part_names) if (parts == k).any()}
    return out


def surface_distance(pred_vertices, pred_faces, scan_points, unit_scale_m: float = 1.0, n_samples: int = 30000, seed: int = 0) -> dict:
    """Both-way distance (mm): scan->fit (scan points to fit samples) and fit->scan."""
    from meshreg.geometry import sample_surface

    rng = np.random.default_rng(seed)
    fit_pts, _, _ = sample_surface(pred_vertices, pred_faces, n_samples, rng)
    scan = scan_points if len(scan_points) <= n_samples else scan_points[rng.choice(len(scan_points), n_samples, replace=False)]
    d_sf, _ = cKDTree(fit_pts).query(scan)
    d_fs, _ = cKDTree(scan_points).query(fit_pts)
    k = unit_scale_m * 1000.0
    return {"scan_to_fit_mm": float(d_sf.mean() * k), "fit_to_scan_mm": float(d_fs.mean() * k)}


def per_vertex_error_mm(pred, gt, unit_scale_m: float = 1.0) -> np.ndarray:
    return np.linalg.norm(pred - gt, axis=1) * unit_scale_m * 1000.0
