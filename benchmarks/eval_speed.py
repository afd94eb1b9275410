"""One Anny evaluation with its gradient (the fits' inner loop), ours against Anny's own operations:
medians of interleaved repetitions (this 2-core machine is shared and noisy).

    .venv/bin/python benchmarks/eval_speed.py [--reps 200] [--json OUT]

Parts: the rest model (phenotype -> rest vertices and bones), the kinematics (pose and placement ->
bone transforms), the skinning, and the whole body (phenotype, pose and placement all free, as in the
scan refinement), on all 13,718 vertices and on the 3,000 the repair's quick refinement sees. The
skinning is :func:`meshreg.skinning.blend_skinning` on both sides (session 13 replaced Anny's warp kernel).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def anny_rest(ph, vertices=None):
    """Anny's own rest model through autograd (what :func:`meshreg.anny_params.rest_model` replaces)."""
    from meshreg import body

    m = body.anny_model()
    _, p, lc, fa = m.get_tensor_inputs(None, ph, None, None)
    out = m.get_rest_model(m._get_phenotype_blendshape_coefficients(p, lc, fa))
    return out if vertices is None else {**out, "rest_vertices": out["rest_vertices"][:, torch.as_tensor(vertices)]}


def anny_kinematics(pose, rot, tr, rest_bone_poses):
    from meshreg import body
    from meshreg.anny_params import pose_matrices

    return body.anny_model().get_bone_transforms(pose_matrices(pose, rot, tr), rest_bone_poses)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--json")
    args = ap.parse_args()
    from meshreg.anny_fit import fit_vertices
    from meshreg.anny_params import rest_model
    from meshreg.kinematics import bone_transforms
    from meshreg.skinning import blend_skinning

    torch.set_num_threads(2)
    gen = torch.Generator().manual_seed(0)
    from meshreg import body

    n_j = body.anny_model().bone_count
    ph = torch.rand(1, 6, generator=gen, dtype=torch.float64).requires_grad_()
    pose = (0.3 * torch.randn(1, n_j, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    rot, tr = (torch.randn(1, 3, generator=gen, dtype=torch.float64).requires_grad_() for _ in range(2))

    def whole(rest_fn, kin_fn, vertices):
        def run():
            rest = rest_fn(ph, vertices)
            t, _ = kin_fn(pose, rot, tr, rest["rest_bone_poses"])
            blend_skinning(rest["rest_vertices"], t, vertices).square().sum().backward()
        return run

    def rest_only(rest_fn):
        def run():
            r = rest_fn(ph)
            (r["rest_vertices"].square().sum() + r["rest_bone_poses"].square().sum()).backward()
        return run

    fixed = {k: v.detach() for k, v in rest_model(ph.detach()).items()}

    def kin_only(kin_fn):
        return lambda: kin_fn(pose, rot, tr, fixed["rest_bone_poses"])[0].square().sum().backward()

    sub = fit_vertices(3000)
    cases = {
        "rest model": (rest_only(anny_rest), rest_only(rest_model)),
        "kinematics": (kin_only(anny_kinematics), kin_only(bone_transforms)),
        "whole body (13,718 vertices)": (whole(anny_rest, anny_kinematics, None), whole(rest_model, bone_transforms, None)),
        "whole body (3,000 vertices)": (whole(anny_rest, anny_kinematics, sub), whole(rest_model, bone_transforms, sub)),
    }
    out = {}
    for name, (theirs, ours) in cases.items():
        times = {"anny": [], "ours": []}
        for f in (theirs, ours):
            for _ in range(5):
                f()
        for _ in range(args.reps):  # interleaved: the machine's noise hits both alike
            for key, f in (("anny", theirs), ("ours", ours)):
                t = time.perf_counter()
                f()
                times[key].append(time.perf_counter() - t)
        med = {k: float(np.median(v)) * 1e3 for k, v in times.items()}
        out[name] = {"anny_ms": round(med["anny"], 2), "ours_ms": round(med["ours"], 2), "ratio": round(med["anny"] / med["ours"], 2)}
        print(f"{name}: Anny's operations {med['anny']:.2f} ms, ours {med['ours']:.2f} ms ({med['anny'] / med['ours']:.2f}x)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"command": "benchmarks/eval_speed.py", "reps": args.reps, "threads": 2, "median_ms": out}, f, indent=1)


if __name__ == "__main__":
    main()
