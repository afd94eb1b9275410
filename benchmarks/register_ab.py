"""The whole `meshreg register` process, wall and CPU seconds, this checkout's code against an
earlier commit's, the two alternating on the same scan (this 2-core machine is shared and noisy:
only runs side by side compare; read the medians and the ratio).

    .venv/bin/python benchmarks/register_ab.py REV [--scan SCAN] [--method M] [--runs 3] [--json OUT]

REV: the commit to compare against (its ``src/`` is unpacked with ``git archive`` into a temporary
folder and put first on PYTHONPATH). SCAN: default the demo's scan (seed 7, 60k
points, written to a temporary folder). M: ``register``'s ``--method`` (default its own; ``nicp`` does the
same work on both sides where the hybrid's path can differ by rounding). Each run is a fresh process, as a user's would be, so the
start-up (torch, Anny, the LVD model) is counted too; the V2V against the synthetic truth shows that
both registered the same scan.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run_once(src: Path, scan: Path, out: Path, method: str | None = None) -> dict:
    """One `meshreg register` process on ``scan`` with the package under ``src`` first on the path."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    extra = ["--method", method] if method else []
    proc = subprocess.run([sys.executable, "-m", "meshreg.cli", "register", str(scan), "-o", str(out), "-q", *extra],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"register failed with {src}: {proc.stderr.strip()}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2)}


def v2v_mm(mesh: Path, gt: Path) -> float:
    import trimesh

    v = np.asarray(trimesh.load(mesh, process=False).vertices)
    return float(np.linalg.norm(v - np.load(gt), axis=1).mean() * 1000.0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("rev", help="the commit to compare against")
    ap.add_argument("--scan", help="a scan file (default: the demo's synthetic scan)")
    ap.add_argument("--method", help="register's --method (default: its default)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="register_ab_"))
    old_src = tmp / "old"
    old_src.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.rev, "src"], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(old_src)], input=archive, check=True)
    sides = {"before": old_src / "src", "after": ROOT / "src"}
    gt = None
    if args.scan:
        scan = Path(args.scan)
        if (scan.parent / "gt.npy").exists() and scan.stem == "scan":  # a `meshreg synth` folder: its truth, in the scan's frame
            gt = scan.parent / "gt.npy"
    else:
        from meshreg import synth

        case = synth.body_case(7, synth.SynthOptions(kind="points", n_points=60_000, wideness=0.0))  # `meshreg demo`'s
        paths = synth.write_case(case, tmp / "scan")
        scan, gt = Path(paths["scan"]), tmp / "scan" / "gt.npy"
    runs = {k: [] for k in sides}
    for i in range(args.runs):
        for name, src in sides.items():
            out = tmp / f"{name}_{i}.ply"
            r = run_once(src, scan, out, args.method)
            if gt is not None and gt.exists():
                r["v2v_mm"] = round(v2v_mm(out, gt), 2)
            runs[name].append(r)
            print(f"{name} run {i + 1}: {r}", flush=True)
    med = {k: {m: float(np.median([r[m] for r in v])) for m in v[0]} for k, v in runs.items()}
    ratio = med["after"]["wall_s"] / med["before"]["wall_s"]
    print(f"median wall {med['before']['wall_s']:.2f} -> {med['after']['wall_s']:.2f} s ({ratio:.2f}x), "
          f"CPU {med['before']['cpu_s']:.1f} -> {med['after']['cpu_s']:.1f} s")
    if args.json:
        with open(args.json, "w") as f:
            method = f" --method {args.method}" if args.method else ""
            json.dump({"command": f"benchmarks/register_ab.py {args.rev}{method} --runs {args.runs}", "scan": str(args.scan or "demo (seed 7)"),
                       "runs": runs, "median": med, "wall_ratio": round(ratio, 3)}, f, indent=1)


if __name__ == "__main__":
    main()
