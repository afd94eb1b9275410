"""Held-out single views (first run in session 36; seeds never used before): structured stances (T-pose, arms up,
walking, sitting, squat), wide poses and depth-camera everyday views, with the single views' rest preference on ties
(``hybrid.SINGLE_VIEW_TIE``) off and on. V2V mean in mm over all vertices.

    .venv/bin/python benchmarks/heldout_single_views.py [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from meshreg import api
from meshreg.methods import hybrid
from meshreg.synth import SynthOptions, body_case

CASES = [(f"{st}_partial", SynthOptions(kind="partial", stance=st, yaw_deg=None, noise_mm=3.0, n_points=40_000), 9600 + i)
         for i, st in enumerate(("tpose", "arms_up", "walking", "sitting", "squat"))]
CASES += [(f"wide_partial_{k}", SynthOptions(kind="partial", wideness=0.8, yaw_deg=None, noise_mm=3.0, n_points=40_000), 9700 + k)
          for k in range(3)]
CASES += [(f"depth_everyday_{k}", SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000, camera_m=2.5),
           9800 + k) for k in range(3)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    args = ap.parse_args()
    shipped, rows = hybrid.SINGLE_VIEW_TIE, []
    for name, opts, seed in CASES:
        case = body_case(seed, opts)
        for tie in (0.0, shipped):
            hybrid.SINGLE_VIEW_TIE = tie
            t = time.perf_counter()
            reg = api.register(case.scan, seed=0)
            v2v = float(np.linalg.norm(reg.vertices - case.gt, axis=1).mean() * 1000)
            rows.append(dict(case=name, seed=seed, tie=tie, v2v=round(v2v, 2), s=round(time.perf_counter() - t, 1),
                             kept=reg.info["prealign"].get("limb_repairs"), suspect=reg.info["fit_quality"].get("suspect")))
            print(rows[-1], flush=True)
    hybrid.SINGLE_VIEW_TIE = shipped
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
