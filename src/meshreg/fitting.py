"""The Python API of the Anny fit: ``fit(registration_or_scan) -> AnnyParams`` and re-posing.

The CLI's ``meshreg fit`` and ``meshreg repose`` call exactly these.
"""
from __future__ import annotations

import time

import numpy as np

from meshreg.anny_params import AnnyParams
from meshreg.errors import Deadline, MeshregError
from meshreg.scan import Scan, load_scan


SCAN_FIT_ITERS = (15, 30, 80)  # L-BFGS iterations per stage before the scan refinement


def is_anny_registration(scan: Scan) -> bool:
    """True when ``scan`` is a mesh in Anny's topology (a registration's output)."""
    from meshreg import body

    return scan.faces is not None and scan.points.shape == body.rest_vertices().shape and \
        scan.faces.shape == body.faces().shape and bool((scan.faces == body.faces()).all())


def fit(source: Scan | str, offsets: bool = False, units: str = "auto", up: str = "auto", method: str | None = None,
        options=None, seed: int = 0, max_seconds: float | None = None, progress: bool = False, camera_eye=None) -> AnnyParams:
    """Fit Anny's pose and phenotype (and ``offsets``: Anny+D) to a registration or a raw scan.

    source: a mesh in Anny's topology (dense correspondences: fitted directly) or any scan
    (registered first with ``method``, default hybrid, then refined on the scan's surface; ``camera_eye``: a depth
    camera's view's eye, as for :func:`meshreg.api.register`).
    Returns :class:`AnnyParams` in the input's units and frame; ``info`` has the timings, the
    fit's distances and Anny's measurements of the fitted body.
    """
    from meshreg import anny_fit, prepare
    from meshreg.api import _register

    import dataclasses

    deadline = Deadline(max_seconds)
    opts = options or anny_fit.FitOptions()
    t0 = time.perf_counter()
    scan = source if isinstance(source, Scan) else load_scan(source)
    timings = {"load": time.perf_counter() - t0}
    if is_anny_registration(scan):
        if camera_eye is not None:
            raise MeshregError("a camera eye is for a raw scan (a depth camera's view); this is a registration in Anny's topology")
        frame = prepare.make_frame(scan, units, up)
        target = frame.to_canonical(scan.points)
        weights, kind, scan_target, reg = np.ones(len(target)), "registration", None, None
    else:
        t = time.perf_counter()
        reg, scan_target, frame = _register(scan, "anny", method, None, units, up, None, progress, seed, deadline, camera_eye)
        target = frame.to_canonical(reg.vertices)
        weights = 0.2 + 0.8 * np.clip(reg.confidence, 0, 1)  # unseen parts of a partial scan count less
        kind = "scan"
        timings["register"] = time.perf_counter() - t
        if options is None:  # the scan refinement follows: a shorter fit to the registration will do
            opts = dataclasses.replace(opts, iters=SCAN_FIT_ITERS)
    frame_d = {"scale": frame.scale, "rotation": frame.rotation.tolist(), "units": frame.units, "up": frame.up}
    t = time.perf_counter()
    params = anny_fit.fit_correspondences(target, weights, opts, frame=frame_d, deadline=deadline, progress=progress)
    timings["fit"] = time.perf_counter() - t
    if scan_target is not None and opts.scan_rounds > 0:
        t = time.perf_counter()
        params = anny_fit.refine_to_scan(params, scan_target.points, target, weights, opts, deadline, scan_target.normals,
                                         camera=scan_target.camera)
        timings["scan_refinement"] = time.perf_counter() - t
    if offsets:
        deadline.check("the Anny+D offsets")
        t = time.perf_counter()
        goal, goal_w = (target, None) if scan_target is None else _surface_goal(params, scan_target.points)
        params = anny_fit.fit_offsets(params, goal, goal_w, smooth=opts.offset_smooth)
        timings["offsets"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    fitted = params.vertices(canonical=True)
    d = np.linalg.norm(fitted - target, axis=1)
    if scan_target is not None:  # a scan: distance to its surface where it was seen
        from scipy.spatial import cKDTree

        d = cKDTree(scan_target.points).query(fitted, workers=2)[0]
    params.residual_mm = d * 1000.0
    params.info.update({
        "input": kind,
        "units": frame.units,
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "options": opts.as_dict(),
        "distance_to_input_mm": {"mean": round(float(d.mean()) * 1000, 3), "median": round(float(np.median(d)) * 1000, 3),
                                 "max": round(float(d.max()) * 1000, 3)},
        "measurements": params.measurements(),
    })
    if reg is not None:
        params.info["registration"] = {"method": reg.method, "timings_s": reg.report()["timings_s"]}
    return params


def _surface_goal(params: AnnyParams, points: np.ndarray, max_distance: float = 0.05):
    """(target (V, 3), weights (V,)): each fitted vertex's nearest scan point, trusted within
    ``max_distance`` (unseen parts of a partial scan get no offset)."""
    from scipy.spatial import cKDTree

    v = params.vertices(canonical=True, with_offsets=False)
    d, j = cKDTree(points).query(v, workers=2)
    return points[j], (d < max_distance).astype(np.float64)


def repose(params: AnnyParams, pose: str | AnnyParams, with_offsets: bool = True) -> np.ndarray:
    """(V, 3) the fitted body in another pose (``rest``, ``apose``, ``tpose`` or another record's),
    in the input's units and frame."""
    return params.reposed(pose).vertices(with_offsets=with_offsets)
