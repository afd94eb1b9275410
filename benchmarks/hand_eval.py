"""Hands (issue 3, item 5): NICP with the ``anny-hand`` template on synthetic hand scans, vs trimesh.

    .venv/bin/python benchmarks/hand_eval.py [--json OUT] [--seeds N]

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

from meshreg import body, geometry, poses
from meshreg.scan import Scan

CASES = [("hand_open", 0.0, "full"), ("hand_curled", 0.5, "full"), ("hand_fist", 1.0, "full"), ("hand_curled_view", 0.5, "partial")]


def curl_axes() -> dict:
    """{finger bone: unit axis} about which a positive angle bends it toward the palm (rest pose)."""
    m = body.anny_model()
    labels = m.bone_labels
    import torch

    with torch.no_grad():
        heads = m(pose_parameters=body.identity_pose(1), phenotype_kwargs=torch.full((1, 6), 0.5, dtype=torch.float64))["bone_poses"][0, :, :3, 3].numpy()
    idx, _ = body.hand_subset("R")
    hand = body.rest_vertices()[idx]
    palm = np.array([heads[labels.index(f"metacarpal{k}.R")] for k in (1, 2, 3, 4)] + [heads[labels.index("wrist.R")]])
    centre = hand.mean(axis=0)
    n = np.linalg.svd(palm - palm.mean(0))[2][2]  # palm normal, up to sign
    axes = {}
    for f in range(1, 6):
        for j in (1, 2, 3):
            b = f"finger{f}-{j}.R"
            child = f"finger{f}-{j + 1}.R" if j < 3 else None
            tip = heads[labels.index(child)] if child else heads[labels.index(b)] + (heads[labels.index(b)] - heads[labels.index(f"finger{f}-{j - 1}.R")])
            d = tip - heads[labels.index(b)]
            a = np.cross(d, n)
            a /= np.linalg.norm(a)
            # the sign that brings the tip nearer the hand's centre
            import roma
            import torch

            r = roma.rotvec_to_rotmat(torch.as_tensor(a * 0.5)).numpy()
            moved = heads[labels.index(b)] + r @ d
            if np.linalg.norm(moved - centre) > np.linalg.norm(tip - centre):
                a = -a
            axes[b] = a
    return axes


def hand_case(seed: int, curl: float, kind: str, n_points: int = 20_000):
    """(scan, ground truth (H, 3)) in metres."""
    rng = np.random.default_rng(seed)
    labels = body.bone_labels()
    angles = {"wrist.R": np.deg2rad([rng.uniform(-30, 30), rng.uniform(-15, 15), rng.uniform(-20, 20)])}
    for b, a in curl_axes().items():
        bend = rng.uniform(0.6, 1.0) * curl * np.deg2rad(90 if not b.startswith("finger1") else 50)
        spread = np.deg2rad(rng.uniform(-10, 10)) if b.endswith("-1.R") else 0.0
        angles[b] = a * bend + np.array([0.0, 0.0, spread])
    pose = poses.angles_to_pose(angles, labels)
    verts = body.pose_bodies(rng.uniform(0, 1, (1, 6)), pose)[0]
    idx, faces = body.hand_subset("R")
    hand = verts[idx]
    yaw = np.deg2rad(rng.uniform(-180, 180))
    c, s = np.cos(yaw), np.sin(yaw)
    hand = (hand - hand.mean(0)) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T + rng.uniform(-0.5, 0.5, 3)
    from meshreg.synth import visible_from

    pts, fid, _ = geometry.sample_surface(hand, faces, n_points * (3 if kind == "partial" else 1), rng)
    nrm = geometry.face_normals(hand, faces)[fid]
    if kind == "partial":
        keep = visible_from(pts, nrm, rng.uniform(-180, 180), pixel=0.002)
        pts, nrm = pts[keep], nrm[keep]
    pts = pts + rng.normal(size=pts.shape) * 0.001 / np.sqrt(3)
    return Scan(points=pts, normals=nrm), hand


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args()
    import trimesh
    from trimesh.registration import nricp_amberg

    from meshreg.api import register
    from meshreg.template import load_template

    tmpl = load_template("anny-hand")
    register(hand_case(1, 0.2, "full")[0], template=tmpl, method="nicp")  # warm-up
    rows = []
    for i, (name, curl, kind) in enumerate(CASES):
        for k in range(args.seeds):
            seed = 7000 + 10 * i + k
            scan, gt = hand_case(seed, curl, kind)
            t = time.perf_counter()
            reg = register(scan, template=tmpl, method="nicp")
            ours_s = time.perf_counter() - t
            ours = float(np.linalg.norm(reg.vertices - gt, axis=1).mean() * 1000)
            src = trimesh.Trimesh(tmpl.vertices - tmpl.vertices.mean(0) + scan.points.mean(0), tmpl.faces, process=False)
            t = time.perf_counter()
            peer_v = nricp_amberg(src, scan.points, use_faces=False)
            peer_s = time.perf_counter() - t
            peer = float(np.linalg.norm(np.asarray(peer_v) - gt, axis=1).mean() * 1000)
            rows.append({"case": f"{name}_{k}", "seed": seed, "ours_mm": ours, "ours_s": ours_s, "peer_mm": peer, "peer_s": peer_s,
                         "yaw_found_deg": reg.info["prealign"].get("yaw_deg")})
            print(f"{name}_{k}: ours {ours:.1f} mm {ours_s:.1f} s | peer {peer:.1f} mm {peer_s:.1f} s", flush=True)
    summary = {"ours_median_mm": float(np.median([r["ours_mm"] for r in rows])), "peer_median_mm": float(np.median([r["peer_mm"] for r in rows])),
               "ours_median_s": float(np.median([r["ours_s"] for r in rows])), "peer_median_s": float(np.median([r["peer_s"] for r in rows]))}
    print(json.dumps(summary))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, {"cases": rows, "summary": summary})


if __name__ == "__main__":
    main()
