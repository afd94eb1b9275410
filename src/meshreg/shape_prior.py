"""Body-model initialisation for the Anny template: fit Anny's 6 phenotype parameters.

NICP slides along cylinders (torso, limbs): a closest point carries no signal along the
axis, so a body whose proportions differ from the template's ends up with vertices shifted
along it. Starting NICP from the Anny body whose phenotype (gender, age, muscle, weight,
height, proportions) best fits the scan removes most of that. The fit alternates a
similarity (Umeyama on trimmed two-way matches) with a Gauss-Newton step on the
phenotype, using a finite-difference Jacobian (one batched body evaluation per iteration).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from meshreg.align import Similarity, two_way_matches, umeyama


def fit_phenotype(target_points: np.ndarray, target_normals: np.ndarray, sim: Similarity, iters: int = 10, n_vertices: int = 3000,
                  ridge: float = 1e-3, prior: float = 0.005, max_step: float = 0.15, pose=None, seed: int = 0, free_scale: bool = False):
    """Fit phenotype (6,) in [0, 1] and a similarity to target_points (N, 3), canonical frame.

    Damped Gauss-Newton: a pull of weight ``prior`` (residuals in template-size units) toward
    the mean phenotype, steps of at most ``max_step``, and the iterate with the lowest trimmed
    distance is kept (Anny blends its phenotype targets piecewise linearly, with kinks at 0.5
    that make plain Gauss-Newton oscillate).

    Returns (rest vertices (V, 3) of the fitted body, Similarity, info dict).
    """
    from meshreg import body

    rng = np.random.default_rng(seed)
    n_all = len(body.rest_vertices())
    sub = np.sort(rng.choice(n_all, min(n_vertices, n_all), replace=False))
    pick = rng.choice(len(target_points), min(6000, len(target_points)), replace=False)
    tgt, tnrm = target_points[pick], target_normals[pick]
    tree = cKDTree(tgt)
    # metric scans: the phenotype (height, age) explains the size, so the pose is rigid.
    # Start from the best of a small (age, height) grid, each placed by a short rigid ICP.
    if free_scale:
        ph = np.full(6, 0.5)
    else:
        ph, sim = _grid_start(tgt, tree, sim, sub, pose)
    h = 0.02
    history, best = [], None
    for it in range(iters):
        batch = np.vstack([ph, ph + h * np.eye(6)])
        batch[1:] = np.clip(batch[1:], 0.0, 1.0)
        step = batch[1:] - ph  # actual finite-difference steps (clipped at the bounds)
        step = np.where(np.abs(step.diagonal()) < 1e-9, -h, step.diagonal())
        batch[1:] = ph + np.diag(step)
        verts = _bodies(batch, pose)[:, sub]  # (7, S, 3)
        base = verts[0]
        jac = (verts[1:] - base[None]) / step[:, None, None]  # (6, S, 3)
        (f_src, f_tgt, d1), (r_tgt, r_src) = two_way_matches(sim.apply(base), tgt, tree)
        # similarity from the current body
        sim = umeyama(np.vstack([base[f_src], base[r_src]]), np.vstack([tgt[f_tgt], tgt[r_tgt]]), with_scale=free_scale)
        x = sim.apply(base)
        # Gauss-Newton on phenotype: residual r = q - x, model x + s R J delta
        jw = sim.scale * np.einsum("ij,ksj->ksi", sim.rotation, jac)  # (6, S, 3)
        # forward matches point-to-plane (fast convergence), reverse matches point-to-point
        n = tnrm[f_tgt]
        r_f = np.einsum("kd,kd->k", tgt[f_tgt] - x[f_src], n)
        a_f = np.einsum("jkd,kd->kj", jw[:, f_src], n)  # (K, 6)
        rv = r_src
        r_r = (tgt[r_tgt] - x[rv]).ravel() * 0.5
        a_r = jw[:, rv].reshape(6, -1).T * 0.5
        a = np.vstack([a_f, a_r])
        r = np.r_[r_f, r_r]
        score = float(d1[f_src].mean())
        if best is None or score < best[0]:
            best = (score, ph.copy(), sim)
        # prior: prior^2 |ph - 0.5|^2 per residual, in the same (metres-at-template-size) units
        lam = (prior * sim.scale) ** 2 * len(r)
        lhs = a.T @ a + (ridge * 1e-2 * len(r) + lam) * np.eye(6)
        delta = np.linalg.solve(lhs, a.T @ r - lam * (ph - 0.5))
        history.append({"iter": it, "trimmed_mean_distance": score, "phenotype": ph.round(4).tolist()})
        ph = np.clip(ph + np.clip(delta, -max_step, max_step), 0.0, 1.0)
    _, ph, sim = best
    verts = _bodies(ph[None], pose)[0]
    labels = body.phenotype_labels()
    return verts, sim, {"phenotype": dict(zip(labels, ph.round(4).tolist())), "history": history}


def _bodies(phenotypes: np.ndarray, pose) -> np.ndarray:
    """(B, V, 3) the bodies of phenotypes (B, 6): at rest (``pose`` None, as ``register`` asks) by our own
    forward pass (:func:`meshreg.anny_params.rest_bodies`, Anny's to 2e-15, without importing Anny), else
    in Anny pose matrices (1, J, 4, 4) by Anny's."""
    from meshreg import body
    from meshreg.anny_params import rest_bodies

    if pose is None:
        return rest_bodies(phenotypes)
    return body.pose_bodies(phenotypes, pose.repeat(len(phenotypes), 1, 1, 1))


def _grid_start(tgt, tree, sim, sub, pose):
    """Best (age, height) start on a grid, the other phenotypes at 0.5; rigid placement."""
    from meshreg.align import icp_similarity

    ages, heights = (0.2, 0.45, 0.7, 1.0), (0.0, 0.33, 0.67, 1.0)
    grid = np.array([[0.5, a, 0.5, 0.5, hgt, 0.5] for a in ages for hgt in heights])
    verts = _bodies(grid, pose)[:, sub]
    best = None
    for ph, v in zip(grid, verts):
        rot = sim.rotation
        top = np.quantile(tgt[:, 2], 0.995) - np.quantile((v @ rot.T)[:, 2], 0.995)
        xy = tgt[:, :2].mean(0) - (v @ rot.T)[:, :2].mean(0)
        init = Similarity(1.0, rot, np.r_[xy, top])
        s, score = icp_similarity(v, tgt, tree, init, iters=4, scale_range=(1.0, 1.0))
        if best is None or score < best[0]:
            best = (score, ph, s)
    return best[1].copy(), best[2]
