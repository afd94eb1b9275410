"""Full scans with a part cut off (a hand or forearm outside the scanner's volume, feet cut at the
ankles): the hybrid's V2V over all vertices and over those in the cut region.

    .venv/bin/python benchmarks/crop_eval.py [--set dev|heldout|fresh|legs] [--unseen-rest W] [--border on|off]
        [--seeds S1,S2] [--json OUT]

Each case is a synthetic full scan (40k points, 3 mm noise, any facing) whose points beyond a
percentile of one axis (x, y horizontal; z up) are removed; the truth's vertices beyond the same plane
are "the cut region". ``dev``: 6 everyday poses cut along +x (the set ``scan_unseen_rest`` was chosen
on, session 23); ``heldout``: 8 others (seeds 9100+: both signs of x and y, wide poses, the rest pose,
the feet cut), run once the setting was chosen; ``fresh``: 8 more (seeds 9200+, the top of the head cut
too), first run in session 24 after ``scan_drop_border`` was chosen on the other two; ``legs``: session
15's scans cut below the knees (the bottom 15% and 28%, everyday poses, seeds 7100-7102). ``--unseen-rest W``
and ``--border`` override the full scans' ``scan_unseen_rest`` (0: session 22's behaviour) and
``scan_drop_border`` (off: session 23's).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from case_set import covered_v2v
from meshreg import body
from meshreg.api import register
from meshreg.coverage import covered
from meshreg.methods import hybrid
from meshreg.scan import Scan
from meshreg.synth import SynthOptions, body_case

# (seed, wideness, axis, sign, percentile): the points beyond the percentile of the axis, on that side, are cut
SETS = {
    "dev": [(9012, 0.35, 0, 1, 92), (9002, 0.35, 0, 1, 95), (9022, 0.35, 0, 1, 93), (9032, 0.35, 0, 1, 94),
            (9042, 0.35, 0, 1, 92), (9052, 0.35, 0, 1, 93)],
    "heldout": [(9100, 0.35, 0, -1, 7), (9101, 0.35, 1, 1, 93), (9102, 0.35, 1, -1, 6), (9103, 0.8, 0, 1, 94),
                (9104, 0.8, 1, -1, 7), (9105, 0.35, 2, -1, 4), (9106, 0.8, 2, -1, 4), (9107, 0.0, 0, 1, 95)],
    "fresh": [(9200, 0.35, 0, 1, 94), (9201, 0.35, 1, -1, 6), (9202, 0.6, 0, -1, 5), (9203, 0.6, 1, 1, 95),
              (9204, 0.0, 1, 1, 96), (9205, 0.35, 2, 1, 97), (9206, 0.35, 0, 1, 90), (9207, 0.8, 0, -1, 6)],
    "legs": [(s, 0.35, 2, -1, q) for q in (15, 28) for s in (7100, 7101, 7102)],
}


def crop_case(seed: int, wideness: float, axis: int, sign: int, q: float):
    """(case with its scan cut, (V,) bool: the truth's vertices in the cut region)."""
    case = body_case(seed, SynthOptions(kind="points", n_points=40_000, wideness=wideness, noise_mm=3.0, yaw_deg=None))
    p, n = case.scan.points, case.scan.normals
    cut = np.percentile(p[:, axis], q)
    keep = p[:, axis] <= cut if sign > 0 else p[:, axis] >= cut
    case.scan = Scan(points=p[keep], normals=n[keep], faces=None)
    return case, (case.gt[:, axis] > cut if sign > 0 else case.gt[:, axis] < cut)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", default="dev", choices=sorted(SETS))
    ap.add_argument("--unseen-rest", type=float)
    ap.add_argument("--border", choices=("on", "off"), help="scan_drop_border of the full scans' refinement")
    ap.add_argument("--seeds", help="comma-separated: only these cases of the set")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.unseen_rest is not None:
        hybrid.FULL_SCAN_REFINEMENT = dict(hybrid.FULL_SCAN_REFINEMENT, scan_unseen_rest=args.unseen_rest)
    if args.border is not None:
        hybrid.FULL_SCAN_REFINEMENT = dict(hybrid.FULL_SCAN_REFINEMENT, scan_drop_border=args.border == "on")
    only = None if not args.seeds else {int(s) for s in args.seeds.split(",")}
    rows = []
    for seed, wideness, axis, sign, q in SETS[args.set]:
        if only is not None and seed not in only:
            continue
        case, hole = crop_case(seed, wideness, axis, sign, q)
        t = time.perf_counter()
        reg = register(case.scan)
        d = np.linalg.norm(reg.vertices - case.gt, axis=1) * 1000
        rows.append({"seed": seed, "case": f"w{wideness:g}_{'+' if sign > 0 else '-'}{'xyz'[axis]}{q:g}",
                     "v2v_mean_mm": round(float(d.mean()), 2), "cut_region_mm": round(float(d[hole].mean()), 1),
                     "cut_vertices": int(hole.sum()), **covered_v2v(reg, case.gt, case.scan.points, 1.0),
                     "cut_uncovered_share": round(float(np.mean(~covered(reg.vertices, case.scan.points, parts=body.vertex_sided_parts(),
                                                                         faces=body.faces())[hole])), 3),
                     "seconds": round(time.perf_counter() - t, 1),
                     "limb_repairs": reg.info["prealign"].get("limb_repairs"), "fit_quality": reg.info.get("fit_quality")})
        print(rows[-1], flush=True)
    v = np.array([r["v2v_mean_mm"] for r in rows])
    summary = {"cases": len(rows), "mean_mm": round(float(v.mean()), 2), "median_mm": round(float(np.median(v)), 2),
               "within_15mm": int((v <= 15).sum()),
               "median_covered_mm": round(float(np.median([r["v2v_covered_mm"] for r in rows])), 2)}
    print(summary)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"set": args.set, "unseen_rest": hybrid.FULL_SCAN_REFINEMENT.get("scan_unseen_rest", 0.0),
                       "drop_border": hybrid.FULL_SCAN_REFINEMENT.get("scan_drop_border", False),
                       "summary": summary, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
