"""How far the hybrid's first scan refinement (``anny_fit.refine_to_scan`` from LVD's explained body)
gets per round: V2V and ``fit_score`` of the body after every round, on a set of ``case_set.py``.

    .venv/bin/python benchmarks/refine_convergence.py --rounds 36 [--iters 15] [--opts '{"scan_plane_both": true}']
        [--set full] [--only 5000,5011] --json OUT

``--opts``: FitOptions fields replacing the hybrid's own (``hybrid.FULL_SCAN_REFINEMENT`` on full
scans); the registration stops after this refinement. Full scans in metres, z up: the truth is in the
refinement's frame. The seconds include the recording (a body and a ``fit_score`` per round).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

from case_set import case_list
from meshreg import anny_fit, metrics
from meshreg.api import fit_score, register
from meshreg.synth import body_case


class _Done(Exception):
    pass


def curve_of(case, rounds: int, iters: int, overrides: dict) -> list:
    """[(round, body V2V mm, fit_score mm, seconds since the refinement began)] of one case."""
    original, curve = anny_fit.refine_to_scan, []

    def refine(params, points, correspondences=None, weights=None, opts=None, deadline=None, normals=None, stop=None):
        if correspondences is None:  # not the first refinement
            return original(params, points, correspondences, weights, opts, deadline, normals, stop)
        o = dataclasses.replace(opts, **{**overrides, "scan_rounds": rounds, "scan_iters": iters})
        t0 = time.perf_counter()

        def record(r, p):
            v = p.vertices(canonical=True)
            curve.append((r, round(metrics.v2v(v, case.gt)["v2v_mean_mm"], 2), round(1000 * fit_score(v, points), 2),
                          round(time.perf_counter() - t0, 2)))
            return False

        record(rounds - 1, original(params, points, correspondences, weights, o, deadline, normals, record))
        raise _Done

    anny_fit.refine_to_scan = refine
    try:
        register(case.scan, method="hybrid")
    except _Done:
        pass
    finally:
        anny_fit.refine_to_scan = original
    return curve


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=36)
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--opts", default="{}")
    ap.add_argument("--set", default="full")
    ap.add_argument("--only")
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    for name, opts, seed in case_list(args.set):
        if args.only and str(seed) not in args.only.split(","):
            continue
        curve = curve_of(body_case(seed, opts, name), args.rounds, args.iters, json.loads(args.opts))
        rows.append({"case": name, "seed": seed, "curve": curve})
        print(seed, name, [c[1:3] for c in curve if c[0] in (0, 11, 23, args.rounds - 1)], curve[-1][3], flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"rounds": args.rounds, "iters": args.iters, "opts": json.loads(args.opts), "rows": rows}, f)


if __name__ == "__main__":
    main()
