"""A depth view's known camera eye (``register(..., camera_eye=)``) against the camera found from the scan, and the
checks that refuse a wrong eye, on ``case_set.py``'s depth views (their eye: ``case.meta["camera_eye"]``).

    .venv/bin/python benchmarks/eye_eval.py [--sets depth,depth_fresh] [--no-normals] [--found] [--json OUT]
    .venv/bin/python benchmarks/eye_eval.py --checks [--json OUT]

The first form registers every view (the hybrid, seed 0) with its true eye given (``--found``: without it, the camera
found from the scan, the control), with the scan's normals or without them (``--no-normals``: a sensor's XYZ alone);
rows: V2V (mm), seconds and the report's ``camera``. ``--checks`` measures, on the prepared targets (no fit), what
``prepare.EYE_SEEN`` and ``EYE_CONVEX`` judge: :func:`meshreg.prepare.seen_from_eye` from the true eye on the 36 depth
views and from an eye 2 m away (a random azimuth) on 20 full scans, and the convex share of the views' estimated normals
turned toward the true eye and toward the eye mirrored through the points (first run in session 52).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from case_set import case_list, warm_up
from meshreg import api, geometry, metrics, prepare, synth
from meshreg.template import ANNY_SIZE
from meshreg.prepare import UNIT_SCALE
from meshreg.synth import body_case


def register_rows(sets, normals: bool, given: bool) -> list:
    """[row] of the hybrid on every view of ``sets``, its true eye given or the camera found."""
    warm_up()
    rows = []
    for which in sets:
        for name, opts, seed in case_list(which):
            case = body_case(seed, dataclasses.replace(opts, normals=normals), name)
            t = time.perf_counter()
            reg = api.register(case.scan, seed=0, camera_eye=case.meta["camera_eye"] if given else None)
            v = metrics.v2v(reg.vertices, case.gt, UNIT_SCALE[case.meta["units"]])["v2v_mean_mm"]
            rows.append({"set": which, "case": name, "seed": seed, "v2v_mean_mm": round(v, 2),
                         "seconds": round(time.perf_counter() - t, 1), "camera": reg.info["prealign"].get("camera")})
            print(which, seed, rows[-1]["v2v_mean_mm"], rows[-1]["seconds"], flush=True)
    return rows


def check_rows() -> list:
    """[row] of the wrong-eye checks' measures on prepared targets (see the module's docstring)."""
    rows = []
    for which, n in (("depth", 24), ("depth_fresh", 12), ("full", 12), ("stances", 8)):
        for name, opts, seed in case_list(which)[:n]:
            case = body_case(seed, opts, name)
            _, frame, target, _ = api._scan_and_target(case.scan, "auto", "z", ANNY_SIZE, 0)
            row = {"set": which, "case": name, "seed": seed}
            if "camera_eye" in case.meta:
                eye = frame.to_canonical(np.asarray(case.meta["camera_eye"], float))
                row["seen_true_eye"] = round(prepare.seen_from_eye(target.points, eye), 3)
                bare = dataclasses.replace(case.scan, normals=None)
                mirrored = 2 * bare.points.astype(np.float64).mean(0) - np.asarray(case.meta["camera_eye"], float)
                for key, e in (("convex_true_eye", case.meta["camera_eye"]), ("convex_mirrored_eye", mirrored)):
                    t = prepare.prepare_target(bare, frame, remove_floor=True, rng=np.random.default_rng(0))
                    toward = frame.to_canonical(np.asarray(e, float)) - t.points
                    nrm = np.where((np.einsum("nd,nd->n", t.normals, toward) > 0)[:, None], t.normals, -t.normals)
                    row[key] = round(geometry.convex_share(t.points, nrm), 3)
            else:
                eye = synth.eye_at(target.points.mean(0), np.random.default_rng(seed).uniform(0, 360), 2.0)
                row["seen_eye_2m"] = round(prepare.seen_from_eye(target.points, eye), 3)
            rows.append(row)
            print(row, flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="depth,depth_fresh")
    ap.add_argument("--no-normals", action="store_true")
    ap.add_argument("--found", action="store_true", help="the control: no eye given, the camera found from the scan")
    ap.add_argument("--checks", action="store_true", help="the wrong-eye checks' measures instead of registrations")
    ap.add_argument("--json")
    a = ap.parse_args()
    rows = check_rows() if a.checks else register_rows(a.sets.split(","), not a.no_normals, not a.found)
    if not a.checks:
        v = [r["v2v_mean_mm"] for r in rows]
        print(f"{len(v)} views: mean {np.mean(v):.2f} mm, {sum(x <= 30 for x in v)} within 30 mm")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
