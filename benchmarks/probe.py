"""A fresh probe: held-out full scans drawn at random from seeds never run before (first run in session 45, seeds
11000-11015), each seed choosing its own stance (one of ``poses.STANCES`` or the sampler's wide poses), scanner (points, a
mesh or a booth), units (m, mm, cm), a floor (1 in 5) and facing; 3 mm noise, 40,000 points. One row per scan: V2V
mean in mm over all vertices, in the file's frame, the worst sided part, the seconds ``api.register`` took, what
``fit_quality`` says and the repairs it ran. Meant to find what the fixed case sets do not: pick a range no session
has run (BENCHMARKS lists those run), and rerun the same seeds after a change.

    .venv/bin/python benchmarks/probe.py --seeds 11000:11016 [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.spatial import cKDTree

from meshreg import api, body, metrics
from meshreg.prepare import UNIT_SCALE
from meshreg.synth import SynthOptions, body_case

STANCES = ("arms_crossed", "hands_on_hips", "hands_behind_head", "kneeling", "lunge", "bending", "knee_up", "reach_up",
           "sitting", "squat", "arms_up", "walking", "tpose", "", "")  # poses.STANCES; "": the sampler's pose alone, wide
KINDS = ("points", "points", "mesh", "booth")
UNITS = ("m", "mm", "cm")
FAR_MM = 50.0  # a scan point this far from the fit counts in far_share


def probe_options(seed: int) -> SynthOptions:
    """The scan seed ``seed`` draws (its own generator, apart from the body's)."""
    rng = np.random.default_rng(seed)
    stance = STANCES[rng.integers(len(STANCES))]
    kind = KINDS[rng.integers(len(KINDS))]
    units = UNITS[rng.integers(len(UNITS))]
    wide = float(rng.choice([0.0, 0.0, 0.2])) if stance else float(rng.choice([0.5, 0.8, 1.0]))
    return SynthOptions(kind=kind, stance=stance, wideness=wide, yaw_deg=None, units=units, noise_mm=3.0,
                        n_points=40_000, floor=bool(rng.random() < 0.2))


def probe_row(seed: int) -> dict:
    o = probe_options(seed)
    case = body_case(seed, o, f"probe{seed}")
    t = time.perf_counter()
    reg = api.register(case.scan, seed=0)
    sec = time.perf_counter() - t
    unit = UNIT_SCALE[case.meta["units"]]  # metres per unit of the scan (and of the truth)
    v2v = metrics.v2v(reg.vertices, case.gt, unit, body.vertex_sided_parts(), body.SIDED_PART_NAMES)
    worst = max(v2v["v2v_part_mean_mm"].items(), key=lambda kv: kv[1])
    far = cKDTree(reg.vertices).query(case.scan.points)[0] * unit * 1000.0 > FAR_MM
    q = reg.info["fit_quality"]
    return {"seed": seed, "stance": o.stance, "kind": o.kind, "units": o.units, "wide": o.wideness, "floor": o.floor,
            "v2v": round(v2v["v2v_mean_mm"], 2), "worst_part": [worst[0], round(worst[1])], "seconds": round(sec, 1),
            "suspect": q.get("suspect"), "relative": q.get("relative_score"), "far_share": round(float(far.mean()), 5),
            "repairs": reg.info["prealign"].get("limb_repairs")}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", required=True, help="START:END (END excluded) or a comma-separated list")
    ap.add_argument("--json")
    a = ap.parse_args()
    if ":" in a.seeds:
        start, end = (int(s) for s in a.seeds.split(":"))
        seeds = range(start, end)
    else:
        seeds = [int(s) for s in a.seeds.split(",")]
    rows = []
    for seed in seeds:
        rows.append(probe_row(seed))
        print(json.dumps(rows[-1]), flush=True)
        if a.json:
            with open(a.json, "w") as f:
                json.dump(rows, f, indent=1)
    v = np.array([r["v2v"] for r in rows])
    print(f"{len(v)} scans: mean {v.mean():.2f} mm, median {np.median(v):.2f}, worst {v.max():.2f}, "
          f"within 15 mm {(v <= 15).sum()} of {len(v)}, flagged {sum(bool(r['suspect']) for r in rows)}")


if __name__ == "__main__":
    main()
