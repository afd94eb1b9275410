"""The garment benchmark (issue 4): ``meshreg garment bench [--quick] --json OUT.json``.

Held-out synthetic garments (seeds 9000+, never used in training) of each type on random Anny bodies.
Per method: the mean correspondence error (mm) between each garment vertex's registered body point and
its true one; penetration: the fraction of the garment's vertices inside the body after re-posing
garment and body (with the registration's transferred skinning weights) to the T-pose and to a
random everyday pose (the worse of the two is reported).
"""
from __future__ import annotations

import time

import numpy as np

from meshreg.garments import TYPES, make_garment

SEED0 = 9000


def _new_pose(params, seed):
    from meshreg import body, poses
    from meshreg.garments import with_pose

    rng = np.random.default_rng(seed)
    return with_pose(params, poses.angles_to_pose(poses.sample_pose_angles(rng, 0.35), body.bone_labels()))


def evaluate(garment, methods, seed: int) -> dict:
    from meshreg.garment_reg import correspondence_error_mm, inside_fraction, register_garment, repose_garment

    row = {}
    targets = [garment.params.reposed("tpose"), _new_pose(garment.params, seed + 1)]
    target_bodies = [p.vertices(canonical=True) for p in targets]
    for m in methods:
        reg = register_garment(garment.vertices, garment.faces, garment.body_vertices, garment.body_faces, m)
        pen = [inside_fraction(repose_garment(garment.vertices, reg, garment.params, p), bv, garment.body_faces)
               for p, bv in zip(targets, target_bodies)]
        row[m] = {"error_mm": float(correspondence_error_mm(reg, garment).mean()), "penetration": max(pen), "seconds": reg.seconds}
    return row


def run(quick: bool = True, methods=None, progress: bool = False) -> dict:
    from meshreg.garment_reg import METHODS

    methods = list(methods or METHODS)
    per_type = 2 if quick else 5
    cases, t0 = [], time.perf_counter()
    for kind in TYPES:
        for k in range(per_type):
            seed = SEED0 + 100 * TYPES.index(kind) + k
            g = make_garment(kind, seed)
            row = {"type": kind, "seed": seed, "vertices": len(g.vertices), **evaluate(g, methods, seed)}
            cases.append(row)
            if progress:
                print(kind, seed, {m: round(row[m]["error_mm"], 1) for m in methods}, flush=True)
    key = {"closest": "closest_point_mm", "nicp": "nicp_mm", "gcn": "gcn_mm"}
    types = {}
    for kind in TYPES:
        rows = [r for r in cases if r["type"] == kind]
        types[kind] = {key[m]: float(np.mean([r[m]["error_mm"] for r in rows])) for m in methods}
        best = "gcn" if "gcn" in methods else "closest"
        types[kind]["penetration"] = float(np.mean([r[best][ "penetration"] for r in rows]))
        types[kind]["penetration_method"] = best
    return {"quick": quick, "types": types, "cases": cases, "seconds": time.perf_counter() - t0}
