"""What a perfect fit scores: the true bodies of synthetic scans against ``api.perfect_fit``, across body sizes and
scanner noise, and the suspect flag's separation on case-set results.

    .venv/bin/python benchmarks/perfect_fit_eval.py [--json OUT] [--rows case_set.json ...]

Part 1: six bodies (a small child to a large adult; mean edge 5.9-13.0 mm), everyday poses, 40k points, 0 / 1 / 3 / 6 /
10 mm of isotropic noise (``SynthOptions.noise_mm``, the RMS of the 3D offset): the true body's ``fit_score`` (less the
sampling excess), ``perfect_fit_mm`` and their ratio (``relative_score``), and ``scan_noise_mm`` (the noise along the
normal, ``noise_mm / sqrt(3)`` for this noise). Part 2 (``--rows``): for each case-set JSON (``case_set.py --json``,
whose rows carry ``fit_quality``), the ``relative_score`` ranges of fits within and beyond 15 mm V2V (30 on single
views) and how many of each the flag marks suspect.
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from meshreg.api import fit_quality
from meshreg.prepare import UNIT_SCALE
from meshreg.synth import SynthOptions, body_case

SEEDS = (5010, 5000, 7, 5011, 5001, 9502)  # mean edge 5.9, 7.7, 9.8, 10.9, 13.0, 12.2 mm
NOISE_MM = (0.0, 1.0, 3.0, 6.0, 10.0)


def truth_rows() -> list:
    rows = []
    for seed in SEEDS:
        for noise in NOISE_MM:
            case = body_case(seed, SynthOptions(kind="points", n_points=40_000, noise_mm=noise, wideness=0.35, yaw_deg=None), "truth")
            unit = UNIT_SCALE[case.meta["units"]]
            q = fit_quality(case.gt * unit, case.scan.points * unit, "anny")
            rows.append({"seed": seed, "noise_mm": noise, **q})
            print(rows[-1], flush=True)
    return rows


def flag_rows(paths: list) -> list:
    out = []
    for path in paths:
        d = json.load(open(path))
        rows = [r for r in d["rows"] if "relative_score" in (r.get("fit_quality") or {})]
        for single in (False, True):
            g = [r for r in rows if (r.get("scores_are") == "view_score") == single]
            if not g:
                continue
            limit = 30.0 if single else 15.0
            rel = np.array([r["fit_quality"]["relative_score"] for r in g])
            bad = np.array([r["v2v_mean_mm"] > limit for r in g])
            sus = np.array([r["fit_quality"]["suspect"] for r in g])
            rng = lambda a: [round(float(a.min()), 3), round(float(a.max()), 3)] if len(a) else None
            out.append({"file": path, "single_views": single, "cases": len(g), "within": int((~bad).sum()), "beyond": int(bad.sum()),
                        "relative_within": rng(rel[~bad]), "relative_beyond": rng(rel[bad]),
                        "suspect_within": int((sus & ~bad).sum()), "suspect_beyond": int((sus & bad).sum())})
            print(out[-1], flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    ap.add_argument("--rows", nargs="*", default=[])
    ap.add_argument("--no-truth", action="store_true", help="part 2 only")
    a = ap.parse_args()
    result = {"truth": [] if a.no_truth else truth_rows(), "flag": flag_rows(a.rows)}
    if result["truth"]:
        rel = np.array([r["relative_score"] for r in result["truth"]])
        print(f"true bodies: relative_score {rel.min():.3f}-{rel.max():.3f} over {len(rel)} scans")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
