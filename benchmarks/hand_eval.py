"""Hands (issue 3, item 5): the ``anny-hand`` template on synthetic hand scans: NICP alone, the hand
LVD alone and the hybrid (LVD, then NICP), vs trimesh's ``nricp_amberg``.

    .venv/bin/python benchmarks/hand_eval.py [--json OUT] [--seeds N] [--methods nicp,lvd,hybrid]

Ground truth: Anny's body with a random phenotype and random finger curls (each finger joint bent
toward the palm by up to ``curl`` x 90 degrees, spread +-10 degrees, the wrist within its limits),
cut to the right hand (the template's 1,602 vertices). Scans: 20k points sampled on the posed hand,
1 mm noise, any facing (a turn about the vertical), full or single-view. V2V in mm.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from meshreg import hands
from meshreg.scan import Scan

CASES = [("hand_open", 0.0, "full"), ("hand_curled", 0.5, "full"), ("hand_fist", 1.0, "full"), ("hand_curled_view", 0.5, "partial")]


def hand_case(seed: int, curl: float, kind: str, n_points: int = 20_000):
    """(scan, ground truth (H, 3)) in metres."""
    rng = np.random.default_rng(seed)
    pose = hands.hand_pose(rng, curl)
    hand = hands.posed_hands(rng.uniform(0, 1, (1, 6)), pose)[0]
    yaw = np.deg2rad(rng.uniform(-180, 180))
    c, s = np.cos(yaw), np.sin(yaw)
    hand = (hand - hand.mean(0)) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T + rng.uniform(-0.5, 0.5, 3)
    pts, nrm = hands.hand_scan(hand, rng, n_points, partial=kind == "partial")
    return Scan(points=pts, normals=nrm), hand


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--methods", default="nicp,lvd,hybrid", help="ours, comma-separated")
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--weights", help="a hand LVD other than the shipped one")
    ap.add_argument("--seed0", type=int, default=7000, help="first seed (7000: the held-out cases; dev runs use others)")
    args = ap.parse_args()
    import trimesh
    from trimesh.registration import nricp_amberg

    from meshreg.api import register
    from meshreg.methods.lvd import infer
    from meshreg.template import load_template

    if args.weights:  # the API loads the shipped model by template name: point that name elsewhere
        infer.SHIPPED["anny-hand"] = infer.Path(args.weights)
    methods = args.methods.split(",")
    tmpl = load_template("anny-hand")
    for m in methods:
        register(hand_case(1, 0.2, "full")[0], template=tmpl, method=m)  # warm-up
    rows = []
    for i, (name, curl, kind) in enumerate(CASES):
        for k in range(args.seeds):
            seed = args.seed0 + 10 * i + k
            scan, gt = hand_case(seed, curl, kind)
            row = {"case": f"{name}_{k}", "seed": seed}
            for m in methods:
                t = time.perf_counter()
                reg = register(scan, template=tmpl, method=m)
                row[f"{m}_s"] = time.perf_counter() - t
                row[f"{m}_mm"] = float(np.linalg.norm(reg.vertices - gt, axis=1).mean() * 1000)
            if not args.no_peer:
                src = trimesh.Trimesh(tmpl.vertices - tmpl.vertices.mean(0) + scan.points.mean(0), tmpl.faces, process=False)
                t = time.perf_counter()
                peer_v = nricp_amberg(src, scan.points, use_faces=False)
                row["peer_s"] = time.perf_counter() - t
                row["peer_mm"] = float(np.linalg.norm(np.asarray(peer_v) - gt, axis=1).mean() * 1000)
            rows.append(row)
            print(row["case"] + ": " + " | ".join(f"{m} {row[m + '_mm']:.1f} mm {row[m + '_s']:.2f} s"
                                                  for m in methods + ([] if args.no_peer else ["peer"])), flush=True)
    names = methods + ([] if args.no_peer else ["peer"])
    summary = {f"{m}_median_{u}": float(np.median([r[f"{m}_{u}"] for r in rows])) for m in names for u in ("mm", "s")}
    for m in names:
        for name, _, _ in CASES:
            summary[f"{m}_median_mm_{name}"] = float(np.median([r[f"{m}_mm"] for r in rows if r["case"].rsplit("_", 1)[0] == name]))
    print(json.dumps(summary))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, {"cases": rows, "summary": summary})


if __name__ == "__main__":
    main()
