"""The benchmark suite: seeded synthetic cases, our NICP and trimesh's nricp_amberg side by side.

Each case is scored against Anny ground truth (V2V in mm, surface distances, wall time,
peak memory). The peer gets the centroid pre-alignment a careful user would do.
"""
from __future__ import annotations

import dataclasses
import resource
import time
import traceback

import numpy as np

from meshreg import metrics
from meshreg.prepare import UNIT_SCALE
from meshreg.synth import SynthOptions, body_case


@dataclasses.dataclass
class BenchCase:
    name: str
    options: SynthOptions
    seed: int


def suite(quick: bool = True) -> list[BenchCase]:
    """The seeded cases. quick: one seed per case; full: three."""
    base = {
        "rest_shape_points": SynthOptions(kind="points", n_points=60_000),
        "rest_shape_mesh": SynthOptions(kind="mesh"),
        "everyday_landmarks": SynthOptions(kind="points", wideness=0.35, n_landmarks=24),
        "partial_view": SynthOptions(kind="partial", n_points=40_000),
        "clutter_mm_yaw": SynthOptions(kind="points", wideness=0.15, floor=True, stray=400, units="mm", yaw_deg=None, offset_m=0.5),
        "wide_pose": SynthOptions(kind="points", wideness=0.8),
    }
    seeds = (1000,) if quick else (1000, 1001, 1002)
    return [BenchCase(f"{name}" + ("" if quick else f"_{s}"), opts, s + 17 * i) for i, (name, opts) in enumerate(base.items()) for s in seeds]


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_ours(case, method="hybrid") -> dict:
    from meshreg import body
    from meshreg.api import register

    lm = None
    if case.landmarks:
        lm = (np.array([l["vertex"] for l in case.landmarks]), np.array([l["point"] for l in case.landmarks]))
    t = time.perf_counter()
    reg = register(case.scan, method=method, landmarks=lm, units="auto")
    dt = time.perf_counter() - t
    scale = UNIT_SCALE[case.meta["units"]]
    out = metrics.v2v(reg.vertices, case.gt, scale, body.vertex_parts(), body.PART_NAMES)
    out.update(metrics.surface_distance(reg.vertices, reg.faces, case.scan.points, scale))
    out["seconds"] = dt
    out["prealign_yaw_deg"] = reg.info["prealign"].get("yaw_deg")
    return out


def run_peer(case, template_vertices, template_faces) -> dict:
    """trimesh.registration.nricp_amberg with defaults, centroid pre-aligned."""
    import trimesh
    from trimesh.registration import nricp_amberg

    scale = UNIT_SCALE[case.meta["units"]]
    pts = case.scan.points * scale  # the peer has no unit handling: give it metres
    src = template_vertices - template_vertices.mean(0) + pts.mean(0)
    source = trimesh.Trimesh(src, template_faces, process=False)
    kwargs = {}
    if case.landmarks:
        kwargs["source_landmarks"] = np.array([l["vertex"] for l in case.landmarks])
        kwargs["target_positions"] = np.array([l["point"] for l in case.landmarks]) * scale
    t = time.perf_counter()
    try:
        if case.scan.is_mesh:
            target = trimesh.Trimesh(pts, case.scan.faces, process=False)
            verts = nricp_amberg(source, target, **kwargs)
        else:
            verts = nricp_amberg(source, pts, use_faces=False, **kwargs)
    except Exception as exc:  # the peer's own failure is a result
        return {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:120] if str(exc) else ''}", "seconds": time.perf_counter() - t}
    dt = time.perf_counter() - t
    from meshreg import body

    out = metrics.v2v(np.asarray(verts), case.gt * scale, 1.0, body.vertex_parts(), body.PART_NAMES)
    out["seconds"] = dt
    return out


def _warm_up(method="hybrid"):
    """One small registration first, so that no case pays the process's one-off costs (template
    decimation, symbolic factorisation, lazy imports); `make demo` measures those."""
    from meshreg.api import register

    register(body_case(1, SynthOptions(kind="points", n_points=20_000)).scan, method=method)


def run_bench(quick: bool = True, peer: bool = True, progress: bool = True, cases=None, method: str = "hybrid") -> dict:
    """Run the suite; returns {"cases": [...], "summary": {...}}."""
    from meshreg import body
    from meshreg.template import load_template

    tmpl = load_template("anny")
    _warm_up(method)
    rows = []
    todo = suite(quick)
    if cases:
        todo = [c for c in todo if any(c.name.startswith(k) for k in cases)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc="bench", unit="case")
    for bc in todo:
        case = body_case(bc.seed, bc.options, bc.name)
        row = {"case": bc.name, "seed": bc.seed, "kind": bc.options.kind, "units": bc.options.units,
               "scan_points": int(len(case.scan.points))}
        try:
            row["ours"] = run_ours(case, method)
        except Exception as exc:
            row["ours"] = {"error": f"{type(exc).__name__}: {exc}", "trace": traceback.format_exc(limit=3)}
        if peer:
            row["peer"] = run_peer(case, tmpl.vertices, tmpl.faces)
            o, p = row["ours"], row["peer"]
            if "v2v_mean_mm" in o and "v2v_mean_mm" in p:
                row["v2v_ratio_peer_over_ours"] = p["v2v_mean_mm"] / o["v2v_mean_mm"]
            if "seconds" in o and "seconds" in p and "error" not in p:
                row["speedup_vs_peer"] = p["seconds"] / o["seconds"]
        row["peak_rss_mb"] = _peak_rss_mb()
        rows.append(row)
        if bar:
            bar.update(1)
            bar.set_postfix_str(f"{bc.name}: {row['ours'].get('v2v_mean_mm', float('nan')):.1f} mm")
    if bar:
        bar.close()
    ours = [r["ours"]["v2v_mean_mm"] for r in rows if "v2v_mean_mm" in r["ours"]]
    summary = {"cases": len(rows), "ours_v2v_median_mm": float(np.median(ours)) if ours else None,
               "ours_seconds_median": float(np.median([r["ours"]["seconds"] for r in rows if "seconds" in r["ours"]])) if ours else None}
    if peer:
        sp = [r["speedup_vs_peer"] for r in rows if "speedup_vs_peer" in r]
        summary["speedup_vs_peer_median"] = float(np.median(sp)) if sp else None
        summary["ours_better_than_peer_on_all"] = all(
            ("error" in r["peer"]) or r["ours"].get("v2v_mean_mm", np.inf) < r["peer"].get("v2v_mean_mm", np.inf) for r in rows)
    import platform

    return {"quick": quick, "peer": peer, "method": method, "machine": {"cpus": __import__("os").cpu_count(), "python": platform.python_version()},
            "cases": rows, "summary": summary}


def format_table(result: dict) -> str:
    head = f"{'case':24s} {'ours mm':>8s} {'p90':>6s} {'<10mm':>6s} {'s':>6s} | {'peer mm':>8s} {'s':>6s} | {'v2v x':>6s} {'speed x':>7s}"
    lines = [head, "-" * len(head)]
    for r in result["cases"]:
        o, p = r["ours"], r.get("peer", {})
        f = lambda d, k, fmt: (fmt % d[k]) if k in d else "-"
        peer_mm = f(p, "v2v_mean_mm", "%.1f") if "error" not in p else "fail"
        lines.append(
            f"{r['case']:24s} {f(o, 'v2v_mean_mm', '%.1f'):>8s} {f(o, 'v2v_p90_mm', '%.1f'):>6s} {f(o, 'within_10mm', '%.2f'):>6s} "
            f"{f(o, 'seconds', '%.1f'):>6s} | {peer_mm:>8s} {f(p, 'seconds', '%.1f'):>6s} | "
            f"{f(r, 'v2v_ratio_peer_over_ours', '%.1f'):>6s} {f(r, 'speedup_vs_peer', '%.1f'):>7s}"
        )
    return "\n".join(lines)


def lvd_convergence(quick: bool = True, cases=None) -> dict:
    """LVD's mean V2V (mm) after each descent iteration, overall and per body part, on the suite.

    Returns {"iterations": [...], "overall": [...], "parts": {part: [...]}, "cases": n} (medians
    over cases; cases that converge early keep their last value).
    """
    from meshreg import body, prepare
    from meshreg.methods.lvd.infer import load_model, predict_target
    from meshreg.template import load_template

    tmpl, model, parts = load_template("anny"), load_model(), body.vertex_parts()
    curves = []
    for bc in suite(quick):
        if cases and not any(bc.name.startswith(k) for k in cases):
            continue
        case = body_case(bc.seed, bc.options, bc.name)
        frame = prepare.make_frame(case.scan)
        target = prepare.prepare_target(case.scan, frame)
        gt = frame.to_canonical(case.gt)
        _, _, info = predict_target(model, target, tmpl, trajectory=True)
        errs = np.array([np.linalg.norm(t - gt, axis=1) * 1000 for t in info["trajectory"]])  # (T, V) mm
        curves.append(errs)
    n = max(len(c) for c in curves)
    pad = np.stack([np.vstack([c, np.repeat(c[-1:], n - len(c), axis=0)]) for c in curves])  # (cases, T, V)
    out = {"iterations": list(range(1, n + 1)), "overall": np.median(pad.mean(2), axis=0).tolist(), "parts": {}, "cases": len(curves)}
    for k, name in enumerate(body.PART_NAMES):
        out["parts"][name] = np.median(pad[:, :, parts == k].mean(2), axis=0).tolist()
    return out


def plot_convergence(conv: dict, path) -> None:
    """The seed's Fig. 1: error per descent iteration, overall and per body part."""
    from meshreg.render import line_plot

    it = conv["iterations"]
    series = {"all vertices": (it, conv["overall"]), **{name: (it, v) for name, v in conv["parts"].items()}}
    line_plot(path, series, "LVD iteration", "V2V mean (mm), median over cases",
              f"LVD descent, {conv['cases']} bench cases", bold="all vertices")
