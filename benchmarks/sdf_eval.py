"""Neural SDFs (issue 5, first part): ellipsoid semi-axes and metaball Chamfer, per encoding.

    .venv/bin/python benchmarks/sdf_eval.py [--json OUT]

Ellipsoid: the seed's (0.29, 0.12, 0.12), 2,000 surface points (with and without normals), 3 seeds;
the semi-axes are read off the extracted mesh (principal half-extents). Metaballs: the seed's
potential (goo 2, threshold 1), 5,000 points with normals, 2 seeds; Chamfer as % of the bounding-box
diagonal. 800 Adam steps, marching cubes at 96^3.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from meshreg import geometry, synth
from meshreg.sdf import SdfOptions, chamfer, extract_mesh, fit_sdf, semi_axes

AXES = np.array([0.29, 0.12, 0.12])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    v, f = synth.ellipsoid(tuple(AXES))
    for enc in ("siren", "fourier"):
        for normals in (True, False):
            for seed in range(3):
                rng = np.random.default_rng(seed)
                pts, fid, _ = geometry.sample_surface(v, f, 2000, rng)
                nrm = geometry.face_normals(v, f)[fid] if normals else None
                t = time.perf_counter()
                field = fit_sdf(pts, nrm, SdfOptions(encoding=enc, seed=seed))
                mv, _ = extract_mesh(field, 96)
                ax = semi_axes(mv)
                err = float((np.abs(ax - AXES) / AXES).max() * 100)
                rows.append({"shape": "ellipsoid", "encoding": enc, "normals": normals, "seed": seed, "semi_axes": ax.round(4).tolist(),
                             "max_axis_error_pct": err, "seconds": time.perf_counter() - t})
                print(rows[-1], flush=True)
    for enc in ("siren", "fourier"):
        for seed in range(2):
            mv0, mf0 = synth.metaballs(seed)
            rng = np.random.default_rng(seed)
            pts, fid, _ = geometry.sample_surface(mv0, mf0, 5000, rng)
            t = time.perf_counter()
            field = fit_sdf(pts, geometry.face_normals(mv0, mf0)[fid], SdfOptions(encoding=enc, seed=seed))
            mv, mf = extract_mesh(field, 96)
            ref, _, _ = geometry.sample_surface(mv0, mf0, 20000, rng)
            got, _, _ = geometry.sample_surface(mv, mf, 20000, rng)
            pct = chamfer(ref, got) / float(np.linalg.norm(np.ptp(mv0, axis=0))) * 100
            rows.append({"shape": "metaballs", "encoding": enc, "normals": True, "seed": seed, "chamfer_pct_diag": pct,
                         "seconds": time.perf_counter() - t})
            print(rows[-1], flush=True)
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, {"rows": rows})


if __name__ == "__main__":
    main()
