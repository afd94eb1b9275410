"""Held-out evaluation of the LVD model alone and of the hybrid, for the model card.

    .venv/bin/python benchmarks/lvd_eval.py [WEIGHTS] [--json OUT]

Cases: seeds 5000+ (never drawn in training, whose pool comes from seed 0's stream), rest /
everyday / wide poses, full and single-view scans, any facing, 3 mm noise. V2V in mm.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from meshreg import metrics, prepare
from meshreg.synth import SynthOptions, body_case
from meshreg.template import load_template

CASES = [(f"{pose}_{kind}_{k}", SynthOptions(kind=kind, wideness=w, yaw_deg=None, noise_mm=3.0, n_points=40_000), 5000 + 10 * i + k)
         for i, (pose, w, kind) in enumerate([("rest", 0.0, "points"), ("everyday", 0.35, "points"), ("wide", 0.8, "points"),
                                              ("everyday", 0.35, "partial")])
         for k in range(3)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("weights", nargs="?")
    ap.add_argument("--json")
    ap.add_argument("--methods", default="lvd")
    ap.add_argument("--seed0", type=int, default=5000, help="first seed (5000: the held-out cases; dev runs use others)")
    ap.add_argument("--only", help="comma-separated case names (default: all 12)")
    args = ap.parse_args()
    from meshreg.api import register
    from meshreg.methods.lvd import infer

    if args.weights:
        infer.SHIPPED["anny"] = infer.Path(args.weights)
    tm = load_template("anny")
    rows = []
    register(body_case(1, SynthOptions(kind="points", n_points=20_000)).scan, method="nicp")  # warm-up
    for name, opts, seed in CASES:
        if args.only and name not in args.only.split(","):
            continue
        seed += args.seed0 - 5000
        case = body_case(seed, opts, name)
        row = {"case": name, "seed": seed}
        for method in args.methods.split(","):
            t = time.perf_counter()
            reg = register(case.scan, method=method)
            row[method] = {"v2v_mean_mm": metrics.v2v(reg.vertices, case.gt, 1.0)["v2v_mean_mm"], "seconds": time.perf_counter() - t}
            if method == "lvd":
                row[method]["lvd_seconds"] = reg.timings["lvd"]
            if method == "hybrid":
                a = reg.info["prealign"]
                row[method].update({k: a.get(k) for k in ("hybrid_choice", "hybrid_scores", "anny_fit_scores", "anny_max_joint_deg", "limb_repairs", "anny_body_score",
                                                          "scan_one_sidedness")})
                row[method]["timings"] = {k: round(v, 3) for k, v in reg.timings.items()}
        rows.append(row)
        print(name, {m: round(row[m]["v2v_mean_mm"], 1) for m in args.methods.split(",")}, flush=True)
    summary = {m: {"v2v_median_mm": float(np.median([r[m]["v2v_mean_mm"] for r in rows])),
                   "seconds_median": float(np.median([r[m]["seconds"] for r in rows]))} for m in args.methods.split(",")}
    print(json.dumps(summary))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, {"cases": rows, "summary": summary})


if __name__ == "__main__":
    main()
