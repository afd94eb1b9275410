"""Neural SDFs and shape spaces (issue 5): the full ``meshreg sdf bench``.

    .venv/bin/python benchmarks/sdf_eval.py [--quick] [--json OUT]

Single fits: the seed's ellipsoid (0.29, 0.12, 0.12) from 2,000 points (SIREN with and without
normals, Fourier features), 3 seeds; metaballs (goo 2, threshold 1) from 5,000 points, 2 seeds;
800 Adam steps, marching cubes at 96^3. Shape spaces of 50 shapes (ellipsoids, Anny bodies, Bezier
curves), auto-decoder and PointNet, 1,500 steps, measured on 5 held-out shapes. See
meshreg/sdf_bench.py.
"""
from __future__ import annotations

import argparse
import json

from meshreg.sdf_bench import run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json")
    args = ap.parse_args()
    result = run(quick=args.quick, progress=True)
    print(json.dumps({"targets": result["targets"], "spaces": result["spaces"]}, indent=1))
    if args.json:
        from meshreg.io_utils import save_json

        save_json(args.json, result)


if __name__ == "__main__":
    main()
