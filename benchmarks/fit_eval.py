"""Held-out evaluation of the Anny fit (issue 6): ours and Anny's own AnnyInverter.

    .venv/bin/python benchmarks/fit_eval.py [--json OUT] [--cases N]

Cases: seeds 6000+ (never used in training or tuning), everyday and wide poses, any facing,
3 mm noise, full and single-view scans, one in millimetres. For each case:

- ``anny_input``: the ground-truth mesh itself (Anny's topology): ours vs AnnyInverter;
- ``registration``: the default registration (hybrid) of the scan, then the fit to it: ours vs AnnyInverter;
- ``scan``: ``meshreg fit SCAN`` end to end (registration, fit, refinement on the scan).

V2V against the ground-truth body in mm; phenotype error as the mean absolute difference
(values in [0, 1]); pose error as the mean angle (degrees) between the fitted and true local
rotations of the bones the sampler moves.
"""
from __future__ import annotations

import argparse
import copy
import json
import time
import warnings

import numpy as np
import torch

from meshreg import body, poses
from meshreg.synth import SynthOptions, body_case

CASES = [("everyday_points", SynthOptions(kind="points", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000)),
         ("wide_points", SynthOptions(kind="points", wideness=0.8, yaw_deg=None, noise_mm=3.0, n_points=40_000)),
         ("everyday_partial", SynthOptions(kind="partial", wideness=0.35, yaw_deg=None, noise_mm=3.0, n_points=40_000)),
         ("everyday_mm_mesh", SynthOptions(kind="mesh", wideness=0.35, yaw_deg=None, noise_mm=3.0, units="mm"))]


def truth(seed: int, opts: SynthOptions):
    """(phenotype (6,), local rotations (J, 3, 3)) that body_case draws for this seed."""
    import roma

    rng = np.random.default_rng(seed)
    ph = rng.uniform(0.0, 1.0, size=(1, 6)) if opts.random_phenotype else np.full((1, 6), 0.5)
    angles = poses.sample_pose_angles(rng, opts.wideness) if opts.wideness > 0 else {}
    pose = poses.angles_to_pose(angles, body.bone_labels())[0, :, :3, :3]
    return ph[0], pose.numpy(), [body.bone_labels().index(b) for b in angles]


def pose_error_deg(rot_fit: np.ndarray, rot_true: np.ndarray, bones) -> float:
    r = np.einsum("jba,jbc->jac", rot_fit[bones], rot_true[bones])
    return float(np.degrees(np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1))).mean())


class Inverter:
    """Anny's AnnyInverter on a float32 copy of the model (it works in float32)."""

    def __init__(self):
        import anny

        self.model = copy.deepcopy(body.anny_model()).to(torch.float32)
        self.inv = anny.AnnyInverter(self.model)

    def __call__(self, target_m: np.ndarray):
        import roma

        t = time.perf_counter()
        with warnings.catch_warnings(), body._quiet():
            warnings.simplefilter("ignore")
            pose, ph, v = self.inv(torch.as_tensor(target_m, dtype=torch.float32)[None])
        sec = time.perf_counter() - t
        pheno = np.array([float(ph[k]) for k in self.model.phenotype_labels])
        return v[0].detach().double().numpy(), pheno, pose[0, :, :3, :3].detach().double().numpy(), sec


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    ap.add_argument("--cases", type=int, default=2, help="seeds per case kind")
    args = ap.parse_args()
    import roma

    from meshreg import anny_fit, fitting, prepare
    from meshreg.api import register
    from meshreg.scan import Scan

    inverter = Inverter()
    v2v = lambda a, b: float(np.linalg.norm(a - b, axis=1).mean() * 1000)
    rows = []
    for i, (kind, opts) in enumerate(CASES):
        for k in range(args.cases):
            seed = 6000 + 10 * i + k
            case = body_case(seed, opts, f"{kind}_{k}")
            scale = prepare.UNIT_SCALE[opts.units]
            gt = case.gt * scale  # metres
            ph_true, rot_true, moved = truth(seed, opts)
            row = {"case": case.name, "seed": seed}

            def ours_on(target, weights=None):
                t = time.perf_counter()
                p = anny_fit.fit_correspondences(target, weights)
                sec = time.perf_counter() - t
                rot = roma.rotvec_to_rotmat(torch.as_tensor(p.pose)).numpy()
                return {"v2v_mm": v2v(p.vertices(canonical=True), gt), "seconds": sec,
                        "phenotype_mae": float(np.abs(p.phenotype - ph_true).mean()),
                        "pose_error_deg": pose_error_deg(rot, rot_true, moved)}

            def inverter_on(target):
                v, ph, rot, sec = inverter(target)
                return {"v2v_mm": v2v(v, gt), "seconds": sec, "phenotype_mae": float(np.abs(ph - ph_true).mean()),
                        "pose_error_deg": pose_error_deg(rot, rot_true, moved)}

            row["anny_input"] = {"ours": ours_on(gt), "anny_inverter": inverter_on(gt)}
            t = time.perf_counter()
            reg = register(case.scan)
            reg_sec = time.perf_counter() - t
            reg_m = reg.vertices * scale
            w = 0.2 + 0.8 * reg.confidence
            row["registration"] = {"registration_v2v_mm": v2v(reg_m, gt), "registration_seconds": reg_sec,
                                   "ours": ours_on(reg_m, w), "anny_inverter": inverter_on(reg_m)}
            t = time.perf_counter()
            params = fitting.fit(case.scan)
            sec = time.perf_counter() - t
            row["scan"] = {"v2v_mm": v2v(params.vertices() * scale, gt), "seconds": sec,
                           "phenotype_mae": float(np.abs(params.phenotype - ph_true).mean()),
                           "timings_s": params.info["timings_s"]}
            rows.append(row)
            print(case.name, json.dumps({"anny_input": {m: round(r["v2v_mm"], 1) for m, r in row["anny_input"].items()},
                                         "registration": {"reg": round(row["registration"]["registration_v2v_mm"], 1),
                                                          "ours": round(row["registration"]["ours"]["v2v_mm"], 1),
                                                          "inverter": round(row["registration"]["anny_inverter"]["v2v_mm"], 1)},
                                         "scan": round(row["scan"]["v2v_mm"], 1), "scan_s": round(sec, 1)}), flush=True)
    med = lambda xs: float(np.median(xs))
    summary = {}
    for src in ("anny_input", "registration"):
        for m in ("ours", "anny_inverter"):
            summary[f"{src}/{m}"] = {key: med([r[src][m][key] for r in rows]) for key in ("v2v_mm", "seconds", "phenotype_mae", "pose_error_deg")}
            summary[f"{src}/{m}"]["v2v_max_mm"] = float(max(r[src][m]["v2v_mm"] for r in rows))
    summary["registration/input"] = {"v2v_mm": med([r["registration"]["registration_v2v_mm"] for r in rows])}
    summary["scan/ours"] = {"v2v_mm": med([r["scan"]["v2v_mm"] for r in rows]), "seconds": med([r["scan"]["seconds"] for r in rows]),
                            "v2v_max_mm": float(max(r["scan"]["v2v_mm"] for r in rows))}
    print(json.dumps(summary, indent=1))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, {"cases": rows, "summary": summary})


if __name__ == "__main__":
    main()
