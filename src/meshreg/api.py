"""The Python API: ``register(scan, ...) -> Registration``. The CLI calls exactly this."""
from __future__ import annotations

import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from meshreg import align, coverage, prepare
from meshreg.errors import Deadline, MeshregError
from meshreg.registration import Registration
from meshreg.scan import Scan, load_scan
from meshreg.template import Template, load_template

METHODS = ("nicp", "lvd", "hybrid")


def register(
    scan: Scan | str,
    template: Template | str = "anny",
    method: str | None = None,
    landmarks=None,
    units: str = "auto",
    up: str = "auto",
    options=None,
    progress: bool = False,
    seed: int = 0,
    max_seconds: float | None = None,
    camera_eye=None,
) -> Registration:
    """Fit ``template`` to ``scan``; the result is in the scan's own units and frame.

    method: ``nicp``, ``lvd`` or ``hybrid`` (LVD, Anny's parametric fit, then NICP; see
    :mod:`meshreg.methods.hybrid`); default hybrid for the Anny templates (body and hand) and nicp
    for any other.
    scan: a :class:`Scan` or a file path. template: ``"anny"``, a mesh path or a Template.
    up: the scan's up axis (z, y, x, -z, -y, -x), or ``auto``: z, unless the scan (with the Anny body
    template) is about as long along a horizontal axis as along z, in which case those axes are
    tried (LVD and Anny's fit, :func:`meshreg.methods.hybrid.start_score`) and one that explains the
    scan clearly better is used (``up_check`` in the report; :func:`_resolve_up`).
    landmarks: a JSON path, or (idx (L,), points (L, 3)) in the scan's units and frame.
    options: method options (:class:`~meshreg.methods.nicp.NicpOptions` for ``nicp``).
    max_seconds: stop with a :class:`MeshregError` once this wall time is spent.
    camera_eye: (3,) where the depth camera of a single view stood, in the scan's units and frame (a depth
    sensor's own frame: the origin), when known: the view is then seen through it, and normals the scan lacks
    are turned toward it (:func:`meshreg.prepare.prepare_target`); otherwise the camera is found from the scan.
    """
    return _register(scan, template, method, landmarks, units, up, options, progress, seed, Deadline(max_seconds), camera_eye)[0]


def _register(scan, template, method, landmarks, units, up, options, progress, seed, deadline, camera_eye=None):
    """register(), also returning the prepared target and the frame: (Registration, Target, Frame)."""
    if method is not None and method not in METHODS:
        raise MeshregError(f"unknown method '{method}'; choose one of {', '.join(METHODS)}")
    timings = {}
    t0 = time.perf_counter()
    is_anny = (isinstance(template, Template) and template.name == "anny") or str(template) == "anny"
    ahead = None
    if str(template) == "anny" and "torch" not in sys.modules:  # read and prepare the scan while torch loads (~1.4 s)
        from meshreg import parallel
        from meshreg.template import ANNY_SIZE

        ahead = parallel.beside(_scan_and_target, scan, units, up, ANNY_SIZE, seed, camera_eye)
    else:
        scan, timings["load_scan"] = _timed(lambda: scan if isinstance(scan, Scan) else load_scan(scan))
        deadline.check("loading the scan")

    t = time.perf_counter()
    target = None
    if isinstance(template, Template) or is_anny:
        tmpl = template if isinstance(template, Template) else load_template("anny")
        if ahead is not None:
            waited = time.perf_counter()
            scan, frame, target, took = ahead.result()
            timings["load_scan"] = took["load_scan"]
            t += time.perf_counter() - waited  # the template's time without the wait for the scan
            if tmpl.size != ANNY_SIZE:  # judged for another size: again, for this one
                target = None
        if target is None:  # a Template object is canonical; a generic one shares the scan's units unless told
            frame = prepare.make_frame(scan, units if is_anny or units != "auto" else "m", up, expected_size_m=tmpl.size)
    else:  # a mesh file in the scan's units and frame
        frame = prepare.frame_for("m" if units == "auto" else units, up)
        tmpl = load_template(template, frame)
    timings["template"] = time.perf_counter() - t
    deadline.check("template set-up")

    if target is None:
        target, timings["prepare"] = _timed(lambda: prepare.prepare_target(scan, frame, remove_floor=is_anny,
                                                                           rng=np.random.default_rng(seed), camera_eye=camera_eye))
    else:
        timings["prepare"] = took["prepare"]
    deadline.check("scan preparation")
    up_check = None
    if up == "auto" and tmpl.name == "anny":
        frame, target, up_check = _resolve_up(scan, frame, target, tmpl, units, seed, deadline, timings, progress, camera_eye)

    def done(reg):
        if up_check is not None:
            reg.info["up_check"] = up_check
        return reg, target, frame

    lm = None
    if landmarks is not None:
        from meshreg.landmarks import load_landmarks

        idx, pts = load_landmarks(landmarks, len(tmpl.vertices)) if isinstance(landmarks, (str, bytes)) or hasattr(landmarks, "__fspath__") else landmarks
        lm = (np.asarray(idx, np.int64), frame.to_canonical(np.asarray(pts, np.float64)))

    from meshreg.methods import nicp as nicp_mod

    opts = options or nicp_mod.NicpOptions()
    if method is None:  # the default: learned + classical on Anny's body and hand, classical on any other template
        method = "hybrid" if tmpl.name in ("anny", "anny-hand") else "nicp"
    if method == "nicp":
        fit = _nicp_pipeline(tmpl, target, lm, opts, seed, progress, deadline, timings)
        return done(_finish(scan, frame, fit["template"], target, *fit["result"], method, fit["history"], timings,
                       opts.as_dict(), fit["align"], t0, lm))

    if tmpl.name not in ("anny", "anny-hand"):
        raise MeshregError(f"--method {method} is trained for the anny and anny-hand templates; use --method nicp with other templates")
    from meshreg.methods.lvd.infer import load_model, predict_target

    t = time.perf_counter()
    model = load_model(template=tmpl.name)
    timings["lvd_load"] = time.perf_counter() - t
    if method == "lvd":
        t = time.perf_counter()
        lvd_verts, lvd_conf, lvd_info = predict_target(model, target, tmpl)
        timings["lvd"] = time.perf_counter() - t
        deadline.check("LVD")
        return done(_finish(scan, frame, tmpl, target, lvd_verts, lvd_conf, None, method,
                       [{"lvd_mean_step": m} for m in lvd_info["mean_step"]], timings, {"lvd": model.cfg.as_dict()},
                       {"lvd": lvd_info}, t0, lm))
    from meshreg.methods import hybrid

    run = hybrid.run if tmpl.name == "anny" else hybrid.run_hand
    fit = run(tmpl, target, model, opts, lm, seed, progress, deadline, timings)
    return done(_finish(scan, frame, fit["template"], target, *fit["result"], method, fit["history"], timings,
                   {**opts.as_dict(), "lvd": model.cfg.as_dict()}, fit["align"], t0, fit["landmarks"]))


def _timed(fn):
    """(fn(), seconds it took)."""
    t = time.perf_counter()
    return fn(), time.perf_counter() - t


def _scan_and_target(scan, units, up, size, seed, camera_eye=None):
    """What :func:`_register` does before the template on Anny's body (torch-free: it runs beside
    torch's import, :func:`meshreg.parallel.beside`): (Scan, Frame, Target, {"load_scan": s, "prepare": s}),
    the frame's units judged for a template ``size`` m tall."""
    scan, t_load = _timed(lambda: scan if isinstance(scan, Scan) else load_scan(scan))
    t = time.perf_counter()
    frame = prepare.make_frame(scan, units, up, expected_size_m=size)
    target = prepare.prepare_target(scan, frame, remove_floor=True, rng=np.random.default_rng(seed), camera_eye=camera_eye)
    return scan, frame, target, {"load_scan": t_load, "prepare": time.perf_counter() - t}


UP_SWITCH = 0.6  # up="auto" leaves z only for an axis whose start score is below this fraction of z's


def _resolve_up(scan, frame, target, tmpl, units, seed, deadline, timings, progress=False, camera_eye=None):
    """``up="auto"`` on the Anny body: (frame, target, report entry or None). The z-up target is kept
    unless :func:`prepare.up_candidates` doubts it; then z and each candidate are scored (LVD's first
    view explained by Anny, ~2 s each) and, if the best scores below ``UP_SWITCH`` times z's, the
    target is prepared again in its frame. Measured: 6 x- and y-up files found (the true axis 0.08-0.56
    times z's score); a z-up single view of the widest pose, doubted, scored 0.67 (z: 177 mm, y: 459). Where a floor
    lies under the body along one horizontal axis alone (:func:`prepare.floor_axes`), that axis takes z's place as the
    one a candidate must clearly beat (a depth camera's own frame with its floor: -y scored 0.56 times z)."""
    floors = prepare.floor_axes(target.points, target.walls)
    cands = prepare.up_candidates(target.points, floors=floors)
    if not cands:
        return frame, target, None
    from meshreg.methods import hybrid
    from meshreg.methods.lvd.infer import load_model

    if progress:
        print(f"the scan is about as long horizontally as along z: testing up = z, {', '.join(cands)} (~2 s each; "
              "--up skips this) ...", file=sys.stderr, flush=True)
    t = time.perf_counter()
    model = load_model(template=tmpl.name)
    from meshreg import parallel

    def score(up):
        deadline.check("testing the up axis")
        pts = target.main_points
        if up != "z":  # a floor under the body read this way goes, as the target's z floor went
            pts = pts[~prepare.floor_under(pts, up)]
        return round(1000 * hybrid.start_score(model, pts @ prepare.up_rotation(up).T, tmpl), 1)

    axes = ["z"] + cands
    scores = dict(zip(axes, parallel.map_tasks(score, axes)))  # independent: both cores (meshreg.parallel)
    base = floors[0] if len(floors) == 1 else "z"  # a floor under the body along one axis makes it the one to beat
    best = min(scores, key=scores.get)
    if scores[best] > UP_SWITCH * scores[base]:  # not clearly better: a wide pose seen once explains badly either way
        best = base
    if best != "z":
        frame = prepare.make_frame(scan, units, best, expected_size_m=tmpl.size)
        target = prepare.prepare_target(scan, frame, remove_floor=True, rng=np.random.default_rng(seed), camera_eye=camera_eye)
    timings["up_check"] = time.perf_counter() - t
    return frame, target, {"chosen": best, "start_scores_mm": scores}


def _nicp_pipeline(tmpl, target, lm, opts, seed, progress, deadline, timings, prefix=""):
    """Pre-alignment, Anny shape prior, NICP. Returns a dict: template, result (verts, conf, match),
    history, align info, landmarks used."""
    t = time.perf_counter()
    sim, align_info = align.prealign(tmpl.vertices, target.points, lm, n_yaw=8 if tmpl.name.startswith("anny") else 1,
                                     rng=np.random.default_rng(seed))
    timings[prefix + "prealign"] = time.perf_counter() - t
    deadline.check("pre-alignment")
    if opts.shape_prior and tmpl.name == "anny":
        from meshreg.shape_prior import fit_phenotype

        t = time.perf_counter()
        rest, sim, prior_info = fit_phenotype(target.points, target.normals, sim, seed=seed, free_scale=opts.prior_free_scale)
        tmpl = tmpl.with_vertices(rest)
        align_info["shape_prior"] = prior_info
        timings[prefix + "shape_prior"] = time.perf_counter() - t
        deadline.check("the shape prior")
    t = time.perf_counter()
    verts_c, conf, match, history = run_nicp(tmpl, target, sim, opts, lm, progress, deadline)
    timings[prefix + "nicp"] = time.perf_counter() - t
    align_info["nicp_mean_move_m"] = round(float(np.linalg.norm(verts_c - sim.apply(tmpl.vertices), axis=1).mean()), 4)
    return {"template": tmpl, "result": (verts_c, conf, match), "history": history, "align": align_info, "landmarks": lm}


# A perfect fit's fit_score grows with the body's size (the scan's points are matched to the fit's vertices: 5-6 mm
# apart on a small child, 13 mm on a large adult) and with the scan's noise. Measured on the true bodies of synthetic
# scans (40k points, 0-10 mm noise, mean edge 5.9-13.0 mm; benchmarks/perfect_fit_eval.py): PERFECT_EDGE * mean edge +
# PERFECT_NOISE * scan_noise is 0.92-1.04 of their score. On the 116 full scans of 9 case sets (BENCHMARKS "Session 30")
# the fits within 15 mm V2V scored at most 0.98 of it, the 4 beyond 1.22-1.63 (an absolute 15 mm missed 6022, 182 mm,
# scoring 13.6), while a perfect fit of a large adult scores 13-14 mm at 3 mm noise and 16 at 10 mm.
PERFECT_EDGE = 0.92
PERFECT_NOISE = 0.68
NOISE_CAP_MM = 6.0  # scan_noise counted at most this (about 10 mm of scanner noise): a fit off the scan cannot excuse itself
SUSPECT_RELATIVE = 1.15  # full scans: fit_score above this multiple of a perfect fit's is suspect
SUSPECT_BODY_RELATIVE = 1.6  # ... or the hybrid's Anny body's (before NICP) above this (good fits up to 1.46; the 4 misses 1.54-2.35, all caught above)
SUSPECT_RELATIVE_VIEW = 1.3  # single views, whose hidden side scores too (48 views: within 30 mm 0.95-2.47, the 13 beyond 1.46-3.12)
UNEXPLAINED_M = 0.02  # metres: a scan point farther than this from a fit's surface is one the fit does not explain
UNEXPLAINED_NOISE = 5.0  # ... or than this many times the scan's noise (scan_noise), where that is farther
SUSPECT_UNEXPLAINED = 0.01  # full scans: more than this share of such points is suspect too (unexplained_share; good fits up to 0.58%)


def scan_noise(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, edge: float | None = None) -> float:
    """The scan's noise across its surface (m; the standard deviation along the normal) as a fit (V, 3) with
    faces (F, 3) sees it: the median distance of points (N, 3) to the tangent plane of their nearest vertex,
    those within 3 mean edges, over 0.6745 (a normal distribution's median absolute value). A noise-free scan
    of the true body gives 0.4-0.9 mm (the planes' own error), 3 mm of isotropic noise 1.8-2.0 (1.73 across).
    ``edge``: the fit's mean edge length if known (:func:`meshreg.geometry.mean_edge_length`)."""
    from meshreg import geometry

    normals = geometry.vertex_normals(vertices, faces)
    d, j = cKDTree(vertices).query(points, workers=-1)
    across = np.abs(np.einsum("ij,ij->i", points - vertices[j], normals[j]))
    near = d < 3.0 * (geometry.mean_edge_length(vertices, faces) if edge is None else edge)
    return float(np.median(across[near]) / 0.6745) if near.any() else float("nan")


def perfect_fit(vertices: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """(mm, mm): what a perfect fit of the Anny body whose fit is ``vertices`` (V, 3) scores on points (N, 3),
    ``PERFECT_EDGE`` times its mean edge plus ``PERFECT_NOISE`` times :func:`scan_noise` (at most
    ``NOISE_CAP_MM``), and that noise."""
    from meshreg import body, geometry

    faces = body.faces()
    edge = geometry.mean_edge_length(vertices, faces)
    noise = 1000.0 * scan_noise(vertices, faces, points, edge)
    noise = NOISE_CAP_MM if not noise <= NOISE_CAP_MM else noise
    return float(PERFECT_EDGE * 1000.0 * edge + PERFECT_NOISE * noise), float(noise)


def relative_score(vertices: np.ndarray, score: float, points: np.ndarray) -> float:
    """A raw :func:`fit_score` (m) of the Anny body whose fit is ``vertices`` (V, 3) on points (N, 3), less what a
    sparse scan adds (:func:`sampling_excess`), over what a perfect fit of that body scores (:func:`perfect_fit`):
    :func:`fit_quality`'s ``relative_score`` for a score known already (the hybrid judges its bodies by it)."""
    perfect, _ = perfect_fit(vertices, points)
    return 1000.0 * (score - _scan_index(points)[1]) / max(perfect, 1e-9)


def unexplained_share(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, far: float = UNEXPLAINED_M) -> float:
    """The share of points (N, 3) farther than ``far`` from a fit's surface, measured to its vertices (V, 3), face
    centres and edge midpoints (faces (F, 3)): Anny's faces are large in places, and to its vertices alone the true
    body left up to 1.3% of a scan's points 3 cm away (BENCHMARKS "Session 48")."""
    tri = vertices[faces]  # (F, 3, 3)
    samples = np.concatenate([vertices, tri.mean(1), (0.5 * (tri + np.roll(tri, -1, axis=1))).reshape(-1, 3)])
    return float(np.mean(cKDTree(samples).query(points, workers=-1)[0] > far))


def fit_quality(vertices: np.ndarray, points: np.ndarray, template_name: str, body_score: float | None = None,
                partial: bool = False, unexplained: np.ndarray | None = None) -> dict:
    """The report's ``fit_quality``: ``fit_score_mm`` (:func:`fit_score`, canonical mm, less what a
    scan sparser than ``SCORE_POINTS`` adds: :func:`sampling_excess`; without that correction a perfect fit
    scored 18-20 mm on a 2,000-point scan against 10-12 at 40,000). ``body_score``: the hybrid's refined
    Anny body's raw fit_score (m) on a full scan, before NICP brings it onto the surface, corrected alike
    (``body_score_mm``): NICP can lay a body that is wrong in places onto the scan.

    On the Anny body template (the one it is calibrated for): ``perfect_fit_mm``, what a perfect fit of this
    body scores on this scan (``PERFECT_EDGE`` times its mean edge, the body's size, plus ``PERFECT_NOISE``
    times :func:`scan_noise`, ``scan_noise_mm``), ``relative_score`` (``fit_score_mm`` over it) and
    ``suspect``: the fit explains the scan poorly (``relative_score`` above ``SUSPECT_RELATIVE``, or the body's
    above ``SUSPECT_BODY_RELATIVE``; on a ``partial`` (single-view) scan, ``single_view``, above ``SUSPECT_RELATIVE_VIEW``).
    With ``unexplained`` points (M, 3) (the report's: the scan's main surface, :attr:`meshreg.prepare.Target.main_points`,
    without clusters kept apart such as an object beside the body; the hybrid's second opinion is triggered without it),
    on a full scan also ``unexplained_share`` (:func:`unexplained_share` of those, beyond ``unexplained_beyond_mm``:
    ``UNEXPLAINED_M`` or ``UNEXPLAINED_NOISE`` times the noise, the farther) and ``suspect`` where it is above ``SUSPECT_UNEXPLAINED``: a limb
    fitted onto another part leaves its own points unexplained, which a mean score barely sees (held-out arms crossed
    11074: the right hand on the face, 29.45 mm V2V at 1.04x a perfect fit's score; BENCHMARKS "Session 48")."""
    excess = _scan_index(points)[1]
    score = 1000.0 * (fit_score(vertices, points) - excess)
    out = {"fit_score_mm": round(score, 2)}
    if body_score is not None:
        out["body_score_mm"] = round(1000.0 * (body_score - excess), 2)
    if template_name == "anny":
        perfect, noise = perfect_fit(vertices, points)
        out.update({"scan_noise_mm": round(noise, 2), "perfect_fit_mm": round(perfect, 2),
                    "relative_score": round(score / max(perfect, 1e-9), 3), "single_view": bool(partial)})
        if partial:
            out["suspect"] = bool(score > SUSPECT_RELATIVE_VIEW * perfect)
        else:
            out["suspect"] = bool(score > SUSPECT_RELATIVE * perfect or out.get("body_score_mm", 0.0) > SUSPECT_BODY_RELATIVE * perfect)
            if unexplained is not None:
                from meshreg import body

                far = max(UNEXPLAINED_M, UNEXPLAINED_NOISE * noise / 1000.0)
                out["unexplained_share"] = round(unexplained_share(vertices, body.faces(), unexplained, far), 5)
                out["unexplained_beyond_mm"] = round(1000.0 * far, 2)
                out["suspect"] = out["suspect"] or out["unexplained_share"] > SUSPECT_UNEXPLAINED
    return out


SCORE_POINTS = 40_000  # the scan density the report's fit_score is calibrated at (prepare_target's max_points)
SAMPLING_SCALE = 0.37  # the closest 80% fit-to-scan distances of a perfect fit, in units of the scan's point spacing


def fit_score(vertices: np.ndarray, points: np.ndarray, seen: np.ndarray | None = None) -> float:
    """How well a fit (V, 3) explains target points (N, 3): mean scan-to-fit distance plus the
    mean of the closest 80% fit-to-scan distances (unseen parts of a partial scan are ignored),
    those of the vertices ``seen`` (V,) bool alone if given. Sparser scans score higher
    (:func:`sampling_excess`); the hybrid's thresholds see this raw score, which on scans of 2k-10k
    points runs more of its repair: measured on 14 such scans, judging them by the corrected score
    instead made them 2.4x faster (median) but 0.1-2.0 mm worse on 8 (better on none), so only the report's
    :func:`fit_quality` is corrected."""
    tree = _scan_index(points)[0]
    d_sf, _ = cKDTree(vertices).query(points, workers=-1)
    d_fs, _ = tree.query(vertices if seen is None else vertices[seen], workers=-1)
    return float(d_sf.mean() + np.sort(d_fs)[: int(0.8 * len(d_fs))].mean())


def sampling_excess(points: np.ndarray, tree: cKDTree | None = None) -> float:
    """What sampling points (N, 3) more sparsely than ``SCORE_POINTS`` adds to a perfect fit's
    fit-to-scan term (m): a surface point's distance to the nearest sample grows as the spacing
    ``s`` (from the 8th neighbour's distance, which hardly depends on whether the samples are random
    or on a grid), so the excess is ``SAMPLING_SCALE * s * (1 - sqrt(N / SCORE_POINTS))``, 0 from
    ``SCORE_POINTS`` up. Measured on everyday poses (3 mm noise), random and voxel-grid samples: the
    truth scored 10.1-11.6 mm at 40k points and 17.8-20.2 / 14.2-16.2 / 12.3-14.2 mm at 2k / 5k / 10k;
    less this excess 10.1-11.6 mm at every density and on both patterns."""
    n = len(points)
    if n >= SCORE_POINTS or n < 10:
        return 0.0
    r, _ = (tree or cKDTree(points)).query(points, k=9, workers=-1)
    spacing = np.sqrt(np.pi / 8) * float(np.median(r[:, 8]))
    return float(SAMPLING_SCALE * spacing * (1.0 - np.sqrt(n / SCORE_POINTS)))


_SCANS: list = []  # [(points, a fingerprint of them, their cKDTree, their sampling_excess)], the last few scored


def _scan_index(points: np.ndarray) -> tuple[cKDTree, float]:
    """(cKDTree, :func:`sampling_excess`) of points (N, 3), kept for the last 4 arrays scored (a fit
    is scored against the same target many times): found by identity, and by a fingerprint of ~100
    of their rows, so that an array changed in place gets a new tree."""
    mark = points[:: max(1, len(points) // 97)].tobytes()
    for p, m, tree, excess in _SCANS:
        if p is points and m == mark:
            return tree, excess
    tree = cKDTree(points)
    _SCANS.insert(0, (points, mark, tree, sampling_excess(points, tree)))
    del _SCANS[4:]
    return _SCANS[0][2], _SCANS[0][3]


def camera_report(target) -> dict:
    """The report's ``camera`` of a single view (a :class:`meshreg.prepare.Target`): the camera :func:`view_score`
    judges through (:attr:`meshreg.prepare.Target.camera`), ``{"kind": "orthographic"}`` or ``{"kind": "pinhole",
    "eye_distance_m": ..., "given": ...}`` (from the points' centroid; given: the caller's ``camera_eye``)."""
    camera = target.camera
    if camera.eye is None:
        return {"kind": "orthographic"}
    return {"kind": "pinhole", "eye_distance_m": round(float(np.linalg.norm(camera.eye - target.points.mean(axis=0))), 2),
            "given": target.eye is not None}


def view_score(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, camera) -> float:
    """:func:`fit_score` for a single-view scan: points (N, 3) against the part of the fit (V, 3) its
    ``camera`` (a :class:`meshreg.geometry.Camera`, the target's :attr:`meshreg.prepare.Target.camera`: facing the
    mean of the scan's normals, orthographic or, where the scan shows one, a pinhole camera's) sees unoccluded, not
    against the whole fit. On single views ``fit_score`` rewards bodies that bring their unseen side
    near the seen points (measured on 4 views from behind: the truth scored 36-52 mm, drifted fits
    26-32); this one does not (the truth 11-23)."""
    from meshreg import geometry
    from meshreg.anny_fit import VIEW_PIXEL

    seen = camera.sees(vertices, geometry.vertex_normals(vertices, faces), VIEW_PIXEL)
    return fit_score(vertices, points, seen)


def _finish(scan, frame, tmpl, target, verts_c, conf, match, method, history, timings, settings, align_info, t0, lm):
    """The Registration record: vertices back in the scan's units and frame."""
    t = time.perf_counter()
    out = frame.to_scan(verts_c)
    if match is None:  # a method without its own matches: nearest prepared point within 2 cm
        d, j = cKDTree(target.points).query(verts_c, workers=-1)
        match = np.where(d < 0.02, j, -1)
    corr = _nearest_raw(scan, frame, verts_c, match, target.kept_raw)
    timings["finish"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    return Registration(
        vertices=out,
        faces=tmpl.faces.copy(),
        correspondences=corr,
        confidence=conf,
        method=method,
        history=history,
        timings=timings,
        settings=settings,
        units=frame.units,
        info={
            "template": tmpl.name,
            "up": frame.up,
            "prealign": align_info,
            "target_points": int(len(target.points)),
            "scan_points": int(target.n_raw),
            "removed_points": target.removed,
            "normals_flipped": bool(target.normals_flipped),
            "landmarks": 0 if lm is None else int(len(lm[0])),
            "fit_quality": fit_quality(verts_c, target.points, tmpl.name, _body_score(align_info), _is_partial(align_info, target),
                                       target.main_points),
            "coverage": coverage.coverage(verts_c, target.points, tmpl.parts, tmpl.part_names, faces=tmpl.faces),
        },
    )


def _is_partial(align_info: dict, target) -> bool:
    """Whether the scan is a single view: as the hybrid judged it, else by its normals' one-sidedness."""
    from meshreg.methods.hybrid import PARTIAL_SIDEDNESS, one_sidedness

    if "scores_are" in align_info:
        return align_info["scores_are"] == "view_score"
    return target.eye is not None or (target.normals is not None and one_sidedness(target.normals) > PARTIAL_SIDEDNESS)


def _body_score(align_info: dict) -> float | None:
    """The hybrid's Anny body's fit_score (m) where the result is that body brought onto a full scan
    (``scores_are`` fit_score, ``hybrid_choice`` anny), else None."""
    if align_info.get("scores_are") == "fit_score" and align_info.get("hybrid_choice") == "anny":
        return align_info.get("anny_body_score")
    return None


def run_nicp(tmpl: Template, target, sim, opts, lm, progress=False, deadline=None):
    """Coarse NICP on the working template, affines carried to full resolution, full refine.

    Returns canonical vertices (V, 3), confidence (V,), match index into target (V,), history.
    """
    from meshreg.methods.nicp import NicpTarget, apply_affines, closest_matches

    coarse = tmpl.coarse(opts.working_vertices)
    size = tmpl.size * sim.scale
    centre = sim.apply(tmpl.vertices).mean(axis=0)
    norm = lambda p: (p - centre) / size
    tgt = NicpTarget(norm(target.points), target.normals, target.border)
    cv = norm(sim.apply(coarse.vertices_for(tmpl.vertices)))
    solver = _cached_solver(coarse, cv, opts.gamma)
    lm_c = None
    if lm is not None:
        _, near = cKDTree(coarse.vertices_for(tmpl.vertices)).query(tmpl.vertices[lm[0]])
        lm_c = (near, norm(lm[1]))
    bar = _progress_bar((len(opts.stiffness) - 1) * opts.max_inner + opts.final_inner, progress)
    deadline = deadline or Deadline()

    def step(level, inner, h):
        if bar:
            bar.update(1)
        deadline.check("NICP")

    try:
        x_c, history = solver.run(tgt, opts, landmarks=lm_c, progress=step)
    finally:
        if bar:
            bar.close()
    fv = norm(sim.apply(tmpl.vertices))
    x_full = coarse.upsample(x_c.reshape(-1, 4, 3)).reshape(-1, 3)
    if opts.refine_full > 0 and len(coarse.vertices) < len(tmpl.vertices):
        full = _cached_solver(tmpl, fv, opts.gamma)
        lm_f = None if lm is None else (lm[0], norm(lm[1]))
        ref_opts = type(opts)(**{**opts.as_dict(), "max_inner": opts.refine_full})
        x_full, h2 = full.run(tgt, ref_opts, x0=x_full, landmarks=lm_f, levels=[opts.stiffness[-1]])
        for h in h2:
            h["full_resolution"] = True
        history += h2
    pos = apply_affines(fv, x_full)
    ok, dist, j, _ = closest_matches(pos, tmpl.faces, tgt, opts, adaptive=False)
    match = np.where(ok, j, -1)
    sigma = 0.01 / size  # 1 cm, in normalised units
    conf = np.where(ok, np.exp(-((dist / sigma) ** 2)), 0.0)
    return pos * size + centre, conf, match, history


def _cached_solver(obj, vertices, gamma):
    from meshreg.methods.nicp import NicpSolver

    cache = obj.__dict__.setdefault("_solvers", {})
    if gamma not in cache:
        cache[gamma] = NicpSolver(vertices, obj.faces, obj.edges, gamma)
    solver = cache[gamma]
    solver.vertices = vertices
    return solver


def _nearest_raw(scan, frame, verts_c, match, kept=None):
    """(V,) index of each vertex's nearest raw scan point/vertex, -1 where unmatched.

    kept: (K,) raw indices to search among (the points that survived cleaning), or all.
    """
    pool = np.arange(len(scan.points)) if kept is None else kept
    raw = frame.to_canonical(scan.points[pool])
    _, near = cKDTree(raw).query(verts_c, workers=-1)
    idx = pool[near]
    return np.where(match >= 0, idx, -1).astype(np.int64)


def _progress_bar(total, enabled):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="nicp", unit="it", leave=False)
