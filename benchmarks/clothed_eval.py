"""The hybrid on scans of clothed bodies (first run in session 39): an Anny body wearing one of
:mod:`meshreg.garments`' garments (t-shirt, trousers, jumpsuit: the skin pushed out 0.5-6 cm with folds and
drape; dress: a tube from the armpits to the knees), seen by a booth of 8 horizontal cameras and one above
(the body under the garment hidden by it), 40k points, 3 mm noise, any facing.

Two truths per template vertex: the body under the clothes (``v2v_body``), and the point of the scanned
surface over it (``v2v_surface``: the garment vertex whose own body point is nearest, where the garment
covers the vertex; the body elsewhere); a registration lands on the scan, so the second is its
correspondence error. Vertices the garment hides without lying over them (between the dress's legs) count in
``v2v_body`` only. ``offset`` is the mean distance between the two truths.

    .venv/bin/python benchmarks/clothed_eval.py [--kinds tshirt,dress] [--seeds 9300,9301] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.spatial import cKDTree

from meshreg import api, geometry, synth
from meshreg.garments import TYPES, make_garment
from meshreg.scan import Scan

COVER_M = 0.02  # a body vertex within this of a garment vertex's body point lies under the garment
SEEDS = (9300, 9301, 9302)
MIN_COS = 0.2  # a camera sees the surface within 78 degrees of face-on


def clothed_case(kind: str, seed: int, n_points: int = 40_000, noise_mm: float = 3.0, wideness: float = 0.35, naked: bool = False):
    """(Scan, body truth (V, 3), surface truth (V, 3), (V,) bool: vertices judged against it, (V,) bool: under the
    garment, meta). ``naked``: the same body and booth without the garment (the control)."""
    rng = np.random.default_rng(seed + 17)
    g = make_garment(kind, seed, wideness)
    bv, bf, gv, gf = g.body_vertices, g.body_faces, g.vertices, g.faces
    yaw = rng.uniform(-180, 180)
    c, s = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    bv, gv, gt = bv @ rot.T, gv @ rot.T, g.gt @ rot.T
    # the surface truth: a covered body vertex lands on the garment vertex whose body point is nearest
    d, near = cKDTree(gt).query(bv)
    covered = d < COVER_M
    surface = bv.copy()
    surface[covered] = gv[near[covered]]
    # what the booth sees of body + garment: points on both, the front-most facing each camera
    allv, allf = (bv, bf) if naked else (np.vstack([bv, gv]), np.vstack([bf, gf + len(bv)]))
    pts, fid, _ = geometry.sample_surface(allv, allf, n_points * 3, rng)  # by area, on the body and the garment
    nrm = geometry.face_normals(allv, allf)[fid]
    on_g = fid >= len(bf)
    _, gnear = cKDTree(bv).query(pts[on_g])
    flip = np.einsum("nd,nd->n", nrm[on_g], pts[on_g] - bv[gnear]) < 0  # the garment's normals outward, away from the body
    nrm[np.flatnonzero(on_g)[flip]] *= -1.0
    keep = np.zeros(len(pts), bool)
    first = rng.uniform(0, 45)
    for k in range(8):  # the booth's horizontal cameras, as synth's, and one looking down
        keep |= synth.visible_from(pts, nrm, first + 45 * k, min_cos=MIN_COS)
    keep |= geometry.visible_from(pts, nrm, np.array([0.0, 0, 1]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 0.008, MIN_COS)
    # body vertices whose own samples the garment hides everywhere: under it (between the dress's legs too)
    seen_body = np.zeros(len(bv), bool)
    _, vnear = cKDTree(bv).query(pts[keep & ~on_g])
    seen_body[vnear] = True
    hidden = ~covered & ~seen_body & (cKDTree(gt).query(bv)[0] < 0.15)
    pts, nrm = pts[keep], nrm[keep]
    if len(pts) > n_points:
        sel = rng.choice(len(pts), n_points, replace=False)
        pts, nrm = pts[sel], nrm[sel]
    pts = pts + rng.normal(size=pts.shape) * noise_mm / 1000 / np.sqrt(3)
    meta = {"kind": kind, "seed": seed, "yaw_deg": round(float(yaw), 1), "covered_share": round(float(covered.mean()), 3),
            "hidden_share": round(float(hidden.mean()), 3), "offset_mm": round(float(np.linalg.norm(surface - bv, axis=1)[covered].mean() * 1000), 1)}
    if naked:
        surface, hidden = bv, np.zeros(len(bv), bool)
    return Scan(points=pts, normals=nrm, faces=None), bv, surface, ~hidden, covered, meta


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kinds", default=",".join(TYPES))
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    ap.add_argument("--method", default="hybrid")
    ap.add_argument("--naked", action="store_true", help="also register each body without its garment (the control)")
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    for kind in args.kinds.split(","):
        for seed in map(int, args.seeds.split(",")):
            for naked in (False, True) if args.naked else (False,):
                scan, body_gt, surface_gt, judged, covered, meta = clothed_case(kind, seed, naked=naked)
                t = time.perf_counter()
                reg = api.register(scan, method=args.method, seed=0)
                sec = time.perf_counter() - t
                err_b = np.linalg.norm(reg.vertices - body_gt, axis=1) * 1000
                err_s = np.linalg.norm(reg.vertices - surface_gt, axis=1) * 1000
                fq = reg.info.get("fit_quality", {})
                pa = reg.info.get("prealign", {})
                r2 = lambda x: round(float(x), 2)
                rows.append({**meta, "naked": naked, "v2v_surface_mm": r2(err_s[judged].mean()), "v2v_body_mm": r2(err_b.mean()),
                             "under_garment_surface_mm": r2(err_s[covered].mean()), "under_garment_body_mm": r2(err_b[covered].mean()),
                             "elsewhere_mm": r2(err_b[~covered & judged].mean()),
                             "seconds": round(sec, 1), "suspect": fq.get("suspect"), "relative_score": fq.get("relative_score"),
                             "body_score_mm": fq.get("body_score_mm"), "kept": pa.get("limb_repairs"), "choice": pa.get("hybrid_choice")})
                print(json.dumps(rows[-1]), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
