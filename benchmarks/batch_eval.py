"""Batch throughput on Ray (issue 7): 20 synthetic scans, 1 worker vs 2 workers.

    .venv/bin/python benchmarks/batch_eval.py [--json OUT] [--scans 20]
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

from meshreg.batch import run_batch
from meshreg.scan import save_scan
from meshreg.synth import SynthOptions, body_case


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json")
    ap.add_argument("--scans", type=int, default=20)
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="meshreg_batch_"))
    try:
        scans = root / "scans"
        for i in range(args.scans):
            case = body_case(8000 + i, SynthOptions(kind="points", n_points=40_000, wideness=0.35, yaw_deg=None, noise_mm=3.0))
            save_scan(scans / f"scan_{i:03d}.ply", case.scan.points, normals=case.scan.normals)
        runs = {}
        for workers in (1, 2):
            s = run_batch(scans, root / f"out_{workers}", workers=workers, progress=False)
            runs[workers] = {k: v for k, v in s.items() if k != "rows"}
            print(workers, "workers:", json.dumps(runs[workers]), flush=True)
        ratio = runs[2]["throughput_scans_per_min"] / runs[1]["throughput_scans_per_min"]
        result = {"runs": runs, "throughput_ratio_2_over_1": ratio}
        print(f"throughput 2 workers / 1 worker: {ratio:.2f}x")
        if args.json:
            from meshreg.io_utils import save_json

            save_json(args.json, result)
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
