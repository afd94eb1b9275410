"""Several `meshreg register` processes at once on this machine, this checkout's code against an
earlier commit's (BENCHMARKS "Session 29"): one alone, two started together, and a second started
4 s after the first (each side's runs in turn, never both sides at once).

    .venv/bin/python benchmarks/side_by_side.py REV [--json OUT]

Each process registers the demo's scan (seed 7, 60k points) and writes its report; the table gives
each process's wall seconds from the start of its group, its ``total`` in the report, and OpenMP's wait
policy it chose (``settings.cpu``; absent before session 29).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def group(src: Path, scan: Path, tmp: Path, n: int, stagger: float = 0.0) -> list[dict]:
    """``n`` register processes, started ``stagger`` s apart; their wall s, report total s and policy."""
    env = {**{k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}, "PYTHONPATH": str(src)}
    t0, procs, starts = time.perf_counter(), [], []
    for i in range(n):
        if i:
            time.sleep(stagger)
        starts.append(time.perf_counter())
        procs.append(subprocess.Popen([sys.executable, "-m", "meshreg.cli", "register", str(scan), "-o", str(tmp / f"{i}.ply"),
                                       "-q", "--report", str(tmp / f"{i}.json")], env=env, stderr=subprocess.PIPE, text=True))
    out = []
    for i, p in enumerate(procs):
        _, err = p.communicate()
        if p.returncode:
            raise SystemExit(f"register failed: {err.strip()}")
        rep = json.loads((tmp / f"{i}.json").read_text())
        out.append({"wall_s": round(time.perf_counter() - starts[i], 1), "total_s": round(rep["timings_s"]["total"], 1),
                    "policy": rep["settings"].get("cpu", {}).get("omp_wait_policy", "(none)")})
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("rev", help="the commit to compare against")
    ap.add_argument("--json")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="side_by_side_"))
    (tmp / "old").mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.rev, "src"], capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tmp / "old")], input=archive, check=True)
    from meshreg import synth

    case = synth.body_case(7, synth.SynthOptions(kind="points", n_points=60_000, wideness=0.0))  # `meshreg demo`'s
    scan = Path(synth.write_case(case, tmp / "scan")["scan"])
    res = {}
    for name, src in (("before", tmp / "old" / "src"), ("after", ROOT / "src")):
        for kind, n, stagger in (("alone", 1, 0.0), ("two together", 2, 0.0), ("second 4 s later", 2, 4.0)):
            r = group(src, scan, tmp, n, stagger)
            res.setdefault(name, {})[kind] = r
            print(f"{name:6s} {kind:17s} " + "; ".join(f"{x['wall_s']:.1f} s wall ({x['total_s']:.1f} in register, {x['policy']})" for x in r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"command": f"benchmarks/side_by_side.py {args.rev}", "runs": res}, indent=1))


if __name__ == "__main__":
    main()
