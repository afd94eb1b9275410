"""Does completing a single-view partial scan with an implicit surface lower registration error?

    .venv/bin/python benchmarks/completion_eval.py SPACE.safetensors [--seeds 6] [--json OUT]

Held-out everyday-pose single-view scans (seeds 5030+, any facing, 3 mm noise, 40k points, metres).
Each scan is registered (hybrid, the default) four ways: directly; after completion with a SIREN
field fitted to the scan alone; after completion with the Anny shape space (its code fitted to the
scan, the scan brought to the space's frame by the direct registration's torso); and, as the upper
bound of any completion, with the true body's unseen side added (oracle). V2V mean in mm.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from meshreg import completion, metrics
from meshreg.api import register
from meshreg.scan import Scan
from meshreg.sdf_space import load_space
from meshreg.synth import SynthOptions, body_case

GAP = 0.03  # completion points are added only farther than 3 cm from every scan point


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("space")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--json")
    args = ap.parse_args()
    space = load_space(args.space)
    from meshreg import body

    faces = body.faces()
    rows = []
    for k in range(args.seeds):
        seed = 5030 + k
        case = body_case(seed, SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000))
        pts, nrm = case.scan.points, case.scan.normals
        row = {"seed": seed}

        def score(name, scan, extra_s=0.0, added=0):
            t = time.perf_counter()
            reg = register(scan)
            row[name] = {"v2v_mean_mm": metrics.v2v(reg.vertices, case.gt, 1.0)["v2v_mean_mm"],
                         "seconds": time.perf_counter() - t + extra_s, "added_points": added}
            return reg

        direct = score("direct", case.scan)
        t = time.perf_counter()
        v, f = completion.complete_with_field(pts, nrm)
        p2, n2, k2 = completion.merge(pts, nrm, v, f, GAP)
        score("field", Scan(points=p2, normals=n2), time.perf_counter() - t, k2)
        t = time.perf_counter()
        r, tr = completion.canonical_transform(direct.vertices)
        v, f = completion.complete_with_space(space, pts, nrm, r, tr)
        p2, n2, k2 = completion.merge(pts, nrm, v, f, GAP)
        row["space_completion_chamfer_mm"] = _chamfer_mm(v, f, case.gt, faces)
        score("space", Scan(points=p2, normals=n2), time.perf_counter() - t, k2)
        p2, n2, k2 = completion.merge(pts, nrm, case.gt, faces, GAP)
        score("oracle", Scan(points=p2, normals=n2), 0.0, k2)
        rows.append(row)
        print(seed, {m: round(row[m]["v2v_mean_mm"], 1) for m in ("direct", "field", "space", "oracle")},
              "space completion chamfer", round(row["space_completion_chamfer_mm"], 1), flush=True)
    summary = {m: {"v2v_median_mm": float(np.median([r[m]["v2v_mean_mm"] for r in rows])),
                   "v2v_mean_mm": float(np.mean([r[m]["v2v_mean_mm"] for r in rows])),
                   "seconds_median": float(np.median([r[m]["seconds"] for r in rows]))} for m in ("direct", "field", "space", "oracle")}
    print(json.dumps(summary, indent=1))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, {"gap_m": GAP, "cases": rows, "summary": summary})


def _chamfer_mm(v, f, gt, faces):
    from meshreg import geometry
    from meshreg.sdf import chamfer

    rng = np.random.default_rng(0)
    a, _, _ = geometry.sample_surface(v, f, 20000, rng)
    b, _, _ = geometry.sample_surface(gt, faces, 20000, rng)
    return chamfer(a, b) * 1000


if __name__ == "__main__":
    main()
