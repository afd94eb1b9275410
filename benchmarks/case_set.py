"""The hybrid on a fixed set of synthetic cases, V2V and seconds per case: the set used to judge a change
to the hybrid (it is chaotic: a change is judged on many cases, not one).

    .venv/bin/python benchmarks/case_set.py [--set full|wide|single|depth|depth_fresh|views|stance_views|stances|stances2|booth|sparse|scenes|fresh|unseen|meshes|poses|reversed|mixed] [--seeds A,B] [--json OUT]

Cases are :mod:`lvd_eval`'s (3 mm noise, any facing, 40k points): ``full``: the 9 held-out full scans
(rest, everyday, wide; seeds 5000+) and the wide scans of the dev seeds 6000-6400 (15); ``single``: the
held-out single views and those of the dev seeds 6000, 6003, 6100-6500 (21 more); ``booth``: the 9
held-out full scans' bodies and poses seen by a booth scanner (``SynthOptions(kind="booth")``: 8 cameras
around the body; no soles, no top of the head, no armpits or crotch); ``sparse``: session 15's 14 sparse
scans (2k / 5k / 10k points on everyday poses, 5k on wide, 3k at rest; seeds 7100+); ``scenes``: everyday
poses (seeds 7100-7102) with a floor and 3,000 stray points, in millimetres 2 m off the origin, without
normals, and remeshed; ``fresh``: 8 wide poses (seeds 8000-8007) and 4 between everyday and wide
(wideness 0.6, seeds 8100-8103), 40k points, 3 mm noise, any facing, first run in session 20 (no rule
was tuned on them before); ``unseen``: the same for 8 wide poses (seeds 8200-8207) and 4 of the widest (wideness 1,
seeds 8300-8303), first run in session 31; ``meshes``: 12 mesh scans (everyday and wide poses, seeds 7300-7302, 3 mm
noise), remeshed as ``scenes``' (``mesh_detail`` 1, ~33k triangles) and as a dense scanner's mesh
(``mesh_detail`` 3, ~530k triangles 1.4 mm across, under 3 mm noise: its faces' normals nearly random), first run in session 25;
``depth``: ``single``'s bodies, poses and views seen by a pinhole camera (a depth sensor) 2 m from the body's centre
(``SynthOptions.camera_m``), first run in session 26; ``poses``: 15 full scans (40k points, 3 mm noise, any facing) of
structured poses (``poses.STANCES``: T-pose, sitting, squat, arms up, walking; seeds 9500-9502), first run in session 27;
``reversed``: scans whose normals point inward, ``meshes``' 6 remeshed scans (``mesh_detail`` 1) with their faces wound the
other way and ``scenes``' 3 everyday point clouds plus 3 wide ones (seeds 7110-7112) with their normals negated, first run in session 29;
``mixed``: ``reversed``' 6 mesh scans with each face wound at random, first run in session 29 (``--as-is``: the control of both).
``depth_fresh``: 12 fresh depth-camera views (everyday poses, any facing, seeds 12000-12011, the camera 1.5, 2 and 3 m
away in turn), first run in session 50 (no rule was tuned on them before). ``views``: 12 fresh orthographic single views (everyday poses, any facing, seeds 9400-9411), first run in session 39 (no
rule was tuned on them before). ``stances``: 16 full scans (40k points, 3 mm noise, any facing) of 8 more structured
poses (``poses.AIMED_STANCES``: arms crossed, hands on hips, hands behind the head, kneeling, a lunge, bending forward, a
knee raised, an arm reaching up; seeds 10000-10001), first run in session 40; ``stances2``: the same stances on other bodies
and facings (seeds 10002-10003), first run in session 40 after the exchange stage was chosen on ``stances``;
``stance_views``: the same 8 stances as 16 orthographic single views (seeds 10200-10201), first run in session 41.
Since session 42 the stances' bent elbows and knees bend as a hinge (BENCHMARKS "Session 42"; before, the elbows bent
sideways too).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from lvd_eval import CASES
from meshreg import metrics
from meshreg.poses import AIMED_STANCES, FIRST_STANCES
from meshreg.prepare import UNIT_SCALE
from meshreg.synth import SynthOptions, body_case

DEV = (6000, 6100, 6200, 6300, 6400)
DEPTH_CAMERA_M = 2.0  # set "depth": the pinhole camera's distance from the body's centre


def case_list(which: str) -> list:
    """[(name, options, seed)] of a set."""
    by_name = {name: (opts, seed) for name, opts, seed in CASES}
    out = []
    if which in ("full", "wide"):
        kinds = ("rest_points", "everyday_points", "wide_points") if which == "full" else ("wide_points",)
        out += [(f"{k}_{i}", *by_name[f"{k}_{i}"]) for k in kinds for i in range(3)]
        out += [(f"wide_points_{i}", by_name[f"wide_points_{i}"][0], by_name[f"wide_points_{i}"][1] + s0 - 5000)
                for s0 in DEV for i in range(3)]
    elif which == "booth":  # the 9 held-out full scans' bodies and poses, as a booth scanner sees them
        out += [(f"{k}_booth_{i}", dataclasses.replace(by_name[f"{k}_points_{i}"][0], kind="booth"), by_name[f"{k}_points_{i}"][1])
                for k in ("rest", "everyday", "wide") for i in range(3)]
    elif which in ("single", "depth"):  # depth: the same views, by a pinhole camera 2 m away (first run in session 26)
        prefix, camera = ("everyday", 0.0) if which == "single" else ("depth", DEPTH_CAMERA_M)
        for s0 in (5000, 6000, 6003) + DEV[1:] + (6500,):
            for i in range(3):
                opts, seed = by_name[f"everyday_partial_{i}"]
                out.append((f"{prefix}_partial_{i}", dataclasses.replace(opts, camera_m=camera), seed + s0 - 5000))
    elif which == "sparse":
        base = SynthOptions(kind="points", noise_mm=3.0, yaw_deg=None)
        grid = [(n, 0.35, s) for n in (2000, 5000, 10000) for s in (7100, 7101, 7102)]
        grid += [(5000, 1.0, s) for s in (7110, 7111, 7112)] + [(3000, 0.0, s) for s in (7120, 7121)]
        out += [(f"sparse_{n}_w{w:g}", dataclasses.replace(base, n_points=n, wideness=w), s) for n, w, s in grid]
    elif which == "fresh":  # first run in session 20, after the rules above were set: 8 wide poses, 4 between
        base = SynthOptions(kind="points", n_points=40_000, noise_mm=3.0, yaw_deg=None)
        out += [(f"fresh_w{w:g}", dataclasses.replace(base, wideness=w), s) for w, s0, n in ((0.8, 8000, 8), (0.6, 8100, 4))
                for s in range(s0, s0 + n)]
    elif which == "unseen":  # first run in session 31, after the rules above were set: 8 wide poses, 4 of the widest
        base = SynthOptions(kind="points", n_points=40_000, noise_mm=3.0, yaw_deg=None)
        out += [(f"unseen_w{w:g}", dataclasses.replace(base, wideness=w), s) for w, s0, n in ((0.8, 8200, 8), (1.0, 8300, 4))
                for s in range(s0, s0 + n)]
    elif which == "scenes":
        base = SynthOptions(kind="points", n_points=40_000, wideness=0.35, noise_mm=3.0, yaw_deg=None)
        scenes = {"floor_stray": dict(floor=True, stray=3000), "mm_offset": dict(units="mm", offset_m=2.0),
                  "no_normals": dict(normals=False), "mesh": dict(kind="mesh")}
        out += [(name, dataclasses.replace(base, **kw), s) for name, kw in scenes.items() for s in (7100, 7101, 7102)]
    elif which == "meshes":  # first run in session 25: mesh scans, as remeshed (detail 1) and as a dense scanner's (detail 3)
        base = SynthOptions(kind="mesh", noise_mm=3.0, yaw_deg=None)
        out += [(f"mesh_d{d}_w{w:g}", dataclasses.replace(base, mesh_detail=d, wideness=w), s)
                for d in (1, 3) for w in (0.35, 0.8) for s in (7300, 7301, 7302)]
    elif which == "poses":  # first run in session 27: structured poses (poses.STANCES), not the sampler's
        base = SynthOptions(kind="points", n_points=40_000, noise_mm=3.0, yaw_deg=None)
        out += [(f"stance_{st}", dataclasses.replace(base, stance=st), s) for st in FIRST_STANCES for s in (9500, 9501, 9502)]
    elif which == "mixed":  # first run in session 29: each face wound at random (mixed_*: see inward())
        mesh = SynthOptions(kind="mesh", noise_mm=3.0, yaw_deg=None)
        out += [(f"mixed_mesh_w{w:g}", dataclasses.replace(mesh, wideness=w), s) for w in (0.35, 0.8) for s in (7300, 7301, 7302)]
    elif which == "reversed":  # first run in session 29: inward normals (reversed_*: see inward())
        base = SynthOptions(kind="points", n_points=40_000, noise_mm=3.0, yaw_deg=None)
        mesh = SynthOptions(kind="mesh", noise_mm=3.0, yaw_deg=None)
        out += [(f"reversed_mesh_w{w:g}", dataclasses.replace(mesh, wideness=w), s) for w in (0.35, 0.8) for s in (7300, 7301, 7302)]
        out += [(f"reversed_points_w{w:g}", dataclasses.replace(base, wideness=w), s) for w, s0 in ((0.35, 7100), (0.8, 7110))
                for s in range(s0, s0 + 3)]
    elif which == "stances":  # first run in session 40: 16 full scans of 8 more stances (poses.AIMED_STANCES)
        base = SynthOptions(kind="points", n_points=40_000, noise_mm=3.0, yaw_deg=None)
        out += [(f"stance_{st}", dataclasses.replace(base, stance=st), s) for st in AIMED_STANCES for s in (10000, 10001)]
    elif which == "stances2":  # first run in session 40 after the exchange stage was set on "stances": the same stances, other bodies
        base = SynthOptions(kind="points", n_points=40_000, noise_mm=3.0, yaw_deg=None)
        out += [(f"stance_{st}", dataclasses.replace(base, stance=st), s) for st in AIMED_STANCES for s in (10002, 10003)]
    elif which == "stance_views":  # first run in session 41: the stances of "stances" as orthographic single views, other bodies
        base = SynthOptions(kind="partial", n_points=40_000, noise_mm=3.0, yaw_deg=None)
        out += [(f"view_{st}", dataclasses.replace(base, stance=st), s) for st in AIMED_STANCES for s in (10200, 10201)]
    elif which == "depth_fresh":  # first run in session 50: 12 fresh depth-camera views, the camera 1.5 / 2 / 3 m away in turn
        base = SynthOptions(kind="partial", n_points=40_000, wideness=0.35, noise_mm=3.0, yaw_deg=None)
        out += [(f"depth_fresh_{(1.5, 2.0, 3.0)[k % 3]:g}m", dataclasses.replace(base, camera_m=(1.5, 2.0, 3.0)[k % 3]), s)
                for k, s in enumerate(range(12000, 12012))]
    elif which == "views":  # first run in session 39: 12 fresh orthographic single views (everyday poses, any facing)
        base = SynthOptions(kind="partial", n_points=40_000, wideness=0.35, noise_mm=3.0, yaw_deg=None)
        out += [("view_partial", base, s) for s in range(9400, 9412)]
    else:
        raise SystemExit(f"unknown set {which}")
    return out


def selected(which: str, seeds: str | None = None) -> list:
    """:func:`case_list` of a set, only the cases whose seed is in ``seeds`` (comma-separated) when given."""
    only = None if not seeds else {int(x) for x in seeds.split(",")}
    return [c for c in case_list(which) if only is None or c[2] in only]


def inward(scan, mixed: bool = False):
    """The scan with its normals pointing inward: a mesh's faces wound the other way, a point cloud's
    normals negated; ``mixed``: a mesh's faces each wound at random (seeded)."""
    if mixed:
        turn = np.random.default_rng(0).random(len(scan.faces)) < 0.5
        faces = scan.faces.copy()
        faces[turn] = faces[turn, ::-1]
        return dataclasses.replace(scan, faces=faces)
    if scan.faces is not None:
        return dataclasses.replace(scan, faces=np.ascontiguousarray(scan.faces[:, ::-1]))
    return dataclasses.replace(scan, normals=-scan.normals)


def warm_up():
    """One small registration first, so that no case pays for the process's start-up."""
    from meshreg.api import register

    register(body_case(1, SynthOptions(kind="points", n_points=20_000)).scan, method="nicp")


def run_case(name: str, opts, seed: int, as_is: bool = False) -> dict:
    """The hybrid on one case: its row (V2V, seconds, the hybrid's choices, timings, fit quality);
    ``as_is``: a ``reversed_`` case's scan as it was made (the control)."""
    from meshreg.api import register

    case = body_case(seed, opts, name)
    scan = inward(case.scan, name.startswith("mixed_")) if name.startswith(("reversed_", "mixed_")) and not as_is else case.scan
    t = time.perf_counter()
    reg = register(scan, method="hybrid")
    sec = time.perf_counter() - t
    a = reg.info["prealign"]
    unit = UNIT_SCALE[case.meta["units"]]  # metres per unit of the scan (and of the truth)
    return {"case": name, "seed": seed, "v2v_mean_mm": round(metrics.v2v(reg.vertices, case.gt, unit)["v2v_mean_mm"], 2),
            **covered_v2v(reg, case.gt, scan.points, unit),
            "seconds": round(sec, 1), "limb_repairs": a.get("limb_repairs"), "choice": a.get("hybrid_choice"),
            "timings": {k: round(v, 2) for k, v in reg.timings.items()}, "fit_quality": reg.info.get("fit_quality"),
            "hybrid_scores": a.get("hybrid_scores"), "scores_are": a.get("scores_are"), "one_sidedness": a.get("scan_one_sidedness"),
            "normals_flipped": reg.info.get("normals_flipped"), "lvd_view": a.get("lvd_view"), "second_opinion": a.get("second_opinion"), "anny_fit_scores": a.get("anny_fit_scores"), "anny_body_score": a.get("anny_body_score")}


def covered_v2v(reg, gt, points, unit: float) -> dict:
    """The report's ``covered_share`` and the V2V (mm) over the fit's vertices the scan covers and over the rest
    (:func:`meshreg.coverage.covered` on the scan's own points, Anny's parts in contact not covered, as in the report;
    ``unit``: metres per unit of the scan)."""
    from meshreg import body
    from meshreg.coverage import covered

    ok = covered(reg.vertices, points, unit=unit, parts=body.vertex_sided_parts(), faces=body.faces())
    e = np.linalg.norm(reg.vertices - gt, axis=1) * unit * 1000.0
    return {"covered_share": reg.info["coverage"]["covered_share"], "v2v_covered_mm": round(float(e[ok].mean()), 2) if ok.any() else None,
            "v2v_uncovered_mm": round(float(e[~ok].mean()), 2) if (~ok).any() else None}


def summarise(rows: list) -> dict:
    """Mean and median V2V, how many within 15 and 30 mm, median and total seconds."""
    v = np.array([r["v2v_mean_mm"] for r in rows])
    s = np.array([r["seconds"] for r in rows])
    return {"cases": len(rows), "mean_mm": round(float(v.mean()), 2), "median_mm": round(float(np.median(v)), 2),
            "within_15mm": int((v <= 15).sum()), "within_30mm": int((v <= 30).sum()),
            "median_s": round(float(np.median(s)), 1), "total_s": round(float(s.sum()), 1),
            "median_covered_share": round(float(np.median([r["covered_share"] for r in rows])), 3),
            "median_covered_mm": round(float(np.median([r["v2v_covered_mm"] for r in rows if r["v2v_covered_mm"] is not None])), 2)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", default="full")
    ap.add_argument("--seeds", help="comma-separated: only these cases of the set")
    ap.add_argument("--as-is", action="store_true", help="set reversed: the scans as made (the control)")
    ap.add_argument("--json")
    args = ap.parse_args()
    warm_up()
    rows = []
    for name, opts, seed in selected(args.set, args.seeds):
        row = run_case(name, opts, seed, args.as_is)
        rows.append(row)
        print(seed, name, row["v2v_mean_mm"], row["seconds"], row["limb_repairs"], flush=True)
    summary = summarise(rows)
    print(summary)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"set": args.set + (" (as is)" if args.as_is else ""), "summary": summary, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
