"""Held-out full scans combining what the other sets vary one at a time (first run in session 37; seeds 9900-9911, never
used before): units (mm, cm, inches), a y-up file, a floor and stray points, no normals, remeshed and dense meshes, a
booth scanner, 5,000 points, structured stances (sitting, walking, arms up, squat, T-pose), 3-5 mm noise, any facing.
``--set stances`` (first run in session 41; seeds 10100-10111, never used before): the same scanner variants on session
40's aimed stances (arms crossed, hands on hips or behind the head, kneeling, a lunge, bending, a knee up, an arm
reaching up), some with a sampled pose added. V2V mean in mm over all vertices, in the file's frame.

    .venv/bin/python benchmarks/heldout_combo.py [--set combo|stances] [--json OUT] [--only NAME,NAME]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from meshreg import api
from meshreg.prepare import UNIT_SCALE
from meshreg.scan import Scan
from meshreg.synth import SynthOptions, body_case

S = SynthOptions
CASES = [  # (name, options, seed, the file's up axis)
    ("points_mm_floor_stray", S(kind="points", wideness=0.6, yaw_deg=None, units="mm", floor=True, stray=500, noise_mm=3.0, n_points=80_000), 9900, "z"),
    ("mesh_cm_offset", S(kind="mesh", wideness=0.8, yaw_deg=None, units="cm", offset_m=1.5, noise_mm=3.0), 9901, "z"),
    ("sitting_in_nonormals", S(kind="points", stance="sitting", wideness=0.3, yaw_deg=None, units="in", normals=False, noise_mm=3.0, n_points=40_000), 9902, "z"),
    ("booth_mm", S(kind="booth", wideness=0.5, yaw_deg=None, units="mm", noise_mm=3.0, n_points=40_000), 9903, "z"),
    ("sparse_5k", S(kind="points", wideness=0.7, yaw_deg=None, noise_mm=3.0, n_points=5_000), 9904, "z"),
    ("points_yup", S(kind="points", wideness=0.5, yaw_deg=None, noise_mm=3.0, n_points=40_000), 9905, "y"),
    ("dense_mesh", S(kind="mesh", wideness=0.4, yaw_deg=None, noise_mm=3.0, mesh_detail=3), 9906, "z"),
    ("walking_noise5", S(kind="points", stance="walking", wideness=0.3, yaw_deg=None, noise_mm=5.0, n_points=40_000), 9907, "z"),
    ("arms_up_mm", S(kind="points", stance="arms_up", yaw_deg=None, units="mm", noise_mm=3.0, n_points=40_000), 9908, "z"),
    ("wide_floor_nonormals", S(kind="points", wideness=1.0, yaw_deg=None, floor=True, normals=False, noise_mm=3.0, n_points=40_000), 9909, "z"),
    ("squat_yup_mm", S(kind="points", stance="squat", yaw_deg=None, units="mm", noise_mm=3.0, n_points=40_000), 9910, "y"),
    ("tpose_mesh_in", S(kind="mesh", stance="tpose", yaw_deg=None, units="in", noise_mm=3.0), 9911, "z"),
]
STANCE_CASES = [  # first run in session 41
    ("arms_crossed_mesh_mm", S(kind="mesh", stance="arms_crossed", wideness=0.2, yaw_deg=None, units="mm", noise_mm=3.0), 10100, "z"),
    ("hands_on_hips_booth_cm", S(kind="booth", stance="hands_on_hips", yaw_deg=None, units="cm", noise_mm=3.0, n_points=40_000), 10101, "z"),
    ("behind_head_yup", S(kind="points", stance="hands_behind_head", yaw_deg=None, noise_mm=3.0, n_points=40_000), 10102, "y"),
    ("kneeling_floor_stray", S(kind="points", stance="kneeling", yaw_deg=None, floor=True, stray=500, noise_mm=3.0, n_points=60_000), 10103, "z"),
    ("lunge_sparse_5k", S(kind="points", stance="lunge", yaw_deg=None, noise_mm=3.0, n_points=5_000), 10104, "z"),
    ("bending_in_nonormals", S(kind="points", stance="bending", yaw_deg=None, units="in", normals=False, noise_mm=3.0, n_points=40_000), 10105, "z"),
    ("knee_up_dense_mesh", S(kind="mesh", stance="knee_up", yaw_deg=None, noise_mm=3.0, mesh_detail=3), 10106, "z"),
    ("reach_up_noise5_wide", S(kind="points", stance="reach_up", wideness=0.3, yaw_deg=None, noise_mm=5.0, n_points=40_000), 10107, "z"),
    ("hands_on_hips_yup_mm", S(kind="points", stance="hands_on_hips", wideness=0.15, yaw_deg=None, units="mm", noise_mm=3.0, n_points=40_000), 10108, "y"),
    ("arms_crossed_booth", S(kind="booth", stance="arms_crossed", yaw_deg=None, noise_mm=3.0, n_points=40_000), 10109, "z"),
    ("kneeling_mesh_in", S(kind="mesh", stance="kneeling", wideness=0.2, yaw_deg=None, units="in", noise_mm=3.0), 10110, "z"),
    ("bending_floor_mm", S(kind="points", stance="bending", yaw_deg=None, floor=True, units="mm", noise_mm=3.0, n_points=60_000), 10111, "z"),
]
SETS = {"combo": CASES, "stances": STANCE_CASES}
Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # z-up -> y-up: (x, y, z) -> (x, z, -y)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", choices=sorted(SETS), default="combo")
    ap.add_argument("--json")
    ap.add_argument("--only", help="comma-separated case names")
    args = ap.parse_args()
    only = args.only.split(",") if args.only else None
    rows = []
    for name, opts, seed, up in SETS[args.set]:
        if only and name not in only:
            continue
        rows.append(run_case(name, opts, seed, up))
        print(rows[-1], flush=True)
    v = np.array([r["v2v_mean_mm"] for r in rows])
    summary = {"cases": len(rows), "mean_mm": round(float(v.mean()), 2), "median_mm": round(float(np.median(v)), 2),
               "within_15mm": int((v <= 15).sum()), "median_s": round(float(np.median([r["seconds"] for r in rows])), 1)}
    print(summary)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": summary, "rows": rows}, f, indent=1)


def run_case(name: str, opts, seed: int, up: str) -> dict:
    """The default registration of one case (written y-up where ``up`` is "y"); its row."""
    case = body_case(seed, opts, name)
    scan, gt = case.scan, case.gt
    if up == "y":
        scan = Scan(points=scan.points @ Y_UP.T, normals=None if scan.normals is None else scan.normals @ Y_UP.T, faces=scan.faces)
        gt = gt @ Y_UP.T
    t = time.perf_counter()
    reg = api.register(scan, seed=0, units="in" if opts.units == "in" else "auto")
    sec = time.perf_counter() - t
    v2v = float(np.linalg.norm(reg.vertices - gt, axis=1).mean() * UNIT_SCALE[case.meta["units"]] * 1000)
    a = reg.info["prealign"]
    return dict(case=name, seed=seed, v2v_mean_mm=round(v2v, 2), seconds=round(sec, 1), limb_repairs=a.get("limb_repairs"),
                suspect=reg.info["fit_quality"].get("suspect"), up=reg.info.get("up"))


if __name__ == "__main__":
    main()
