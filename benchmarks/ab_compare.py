"""Two copies of meshreg on the same cases, interleaved: case 1 by A, then by B, then case 2 ... (one
at a time; this 2-core machine's speed drifts, so timings taken minutes apart do not compare).

    .venv/bin/python benchmarks/ab_compare.py A_DIR B_DIR [--set full|single|wide] [--seeds A,B] [--json OUT]

A_DIR and B_DIR each hold a ``meshreg`` package (a snapshot: ``mkdir /tmp/a && git archive REV src/meshreg |
tar -x -C /tmp/a && mv /tmp/a/src/meshreg /tmp/a/``). Each runs in its own long-lived process (started and
warmed up once) on the cases and rows of this script's :mod:`case_set` (the same for both).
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
import json, sys
import meshreg
from case_set import case_list, run_case, warm_up
print("meshreg from", meshreg.__file__, file=sys.stderr, flush=True)
warm_up()
cases = {(n, s): o for n, o, s in case_list(sys.argv[1])}
print("ready", flush=True)
for line in sys.stdin:
    name, seed = json.loads(line)
    print(json.dumps(run_case(name, cases[(name, seed)], seed)), flush=True)
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--set", default="full")
    ap.add_argument("--seeds", help="comma-separated: only these cases of the set")
    ap.add_argument("--json")
    args = ap.parse_args()
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, here)
    from case_set import selected, summarise

    procs = {}
    for key, root in (("a", args.a), ("b", args.b)):
        env = {**os.environ, "PYTHONPATH": f"{root}{os.pathsep}{here}"}  # the snapshot's meshreg, this script's cases
        procs[key] = subprocess.Popen([sys.executable, "-c", WORKER, args.set], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      text=True, env=env, cwd=root)
        while procs[key].stdout.readline().strip() != "ready":  # one warm-up at a time
            pass
    rows = []
    for name, _, seed in selected(args.set, args.seeds):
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
    summary = {key: summarise([r[key] for r in rows]) for key in ("a", "b")}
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
