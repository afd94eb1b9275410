"""Two copies of meshreg on the same cases, interleaved: case 1 by A, then by B, then case 2 ... (one
at a time; this 2-core machine's speed drifts, so timings taken minutes apart do not compare).

    .venv/bin/python benchmarks/ab_compare.py A_DIR B_DIR [--set full|single|wide] [--json OUT]

A_DIR and B_DIR each hold a ``meshreg`` package and ``benchmarks/`` (a snapshot:
``mkdir /tmp/a && git archive REV src/meshreg benchmarks | tar -x -C /tmp/a && mv /tmp/a/src/meshreg /tmp/a/``).
Each runs in its own long-lived process (started and warmed up once); the cases are :mod:`case_set`'s.
Prints and writes per case V2V and seconds of both, and the medians and the per-case time ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

WORKER = r"""
import json, sys, time
from case_set import case_list
from meshreg import metrics
from meshreg.api import register
from meshreg.synth import SynthOptions, body_case
register(body_case(1, SynthOptions(kind="points", n_points=20_000)).scan, method="nicp")  # warm-up
cases = {(n, s): o for n, o, s in case_list(sys.argv[1])}
import meshreg
print("meshreg from", meshreg.__file__, file=sys.stderr, flush=True)
print("ready", flush=True)
for line in sys.stdin:
    name, seed = json.loads(line)
    case = body_case(seed, cases[(name, seed)], name)
    t = time.perf_counter()
    reg = register(case.scan, method="hybrid")
    sec = time.perf_counter() - t
    print(json.dumps({"v2v_mean_mm": round(metrics.v2v(reg.vertices, case.gt, 1.0)["v2v_mean_mm"], 2), "seconds": round(sec, 2),
                      "limb_repairs": reg.info["prealign"].get("limb_repairs")}), flush=True)
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--set", default="full")
    ap.add_argument("--json")
    args = ap.parse_args()
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from case_set import case_list

    procs = {}
    for key, root in (("a", args.a), ("b", args.b)):
        env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{os.path.join(root, 'benchmarks')}"}
        procs[key] = subprocess.Popen([sys.executable, "-c", WORKER, args.set], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      text=True, env=env, cwd=root)
        while procs[key].stdout.readline().strip() != "ready":  # one warm-up at a time
            pass
    rows = []
    for name, _, seed in case_list(args.set):
        row = {"case": name, "seed": seed}
        for key, p in procs.items():
            p.stdin.write(json.dumps([name, seed]) + "\n")
            p.stdin.flush()
            row[key] = json.loads(p.stdout.readline())
        rows.append(row)
        print(seed, name, "A", row["a"]["v2v_mean_mm"], row["a"]["seconds"], "B", row["b"]["v2v_mean_mm"], row["b"]["seconds"], flush=True)
    for p in procs.values():
        p.stdin.close()
        p.wait()
    summary = {}
    for key in ("a", "b"):
        v = np.array([r[key]["v2v_mean_mm"] for r in rows])
        s = np.array([r[key]["seconds"] for r in rows])
        summary[key] = {"median_mm": round(float(np.median(v)), 2), "mean_mm": round(float(v.mean()), 2), "within_15mm": int((v <= 15).sum()),
                        "within_30mm": int((v <= 30).sum()), "median_s": round(float(np.median(s)), 2), "total_s": round(float(s.sum()), 1)}
    ratio = [r["a"]["seconds"] / r["b"]["seconds"] for r in rows]
    summary["median_time_ratio_a_over_b"] = round(float(np.median(ratio)), 3)
    summary["cases_worse_in_b_by_0.3mm"] = sum(r["b"]["v2v_mean_mm"] > r["a"]["v2v_mean_mm"] + 0.3 for r in rows)
    summary["cases_better_in_b_by_0.3mm"] = sum(r["b"]["v2v_mean_mm"] < r["a"]["v2v_mean_mm"] - 0.3 for r in rows)
    print(json.dumps(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"a": args.a, "b": args.b, "set": args.set, "summary": summary, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
