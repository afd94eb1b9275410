"""Garment-to-body registration, skinning transfer and re-posing (issue 4).

Each garment vertex is registered to a point on the body surface (a body triangle and barycentric
coordinates). Methods:

* ``closest``: the nearest body surface point (the classical transfer);
* ``nicp``: our optimal-step NICP with the garment as the template and the body as the target
  (the garment is deformed onto the body, then each deformed vertex takes its nearest body point);
* ``gcn`` (the default): the shipped graph network (meshreg.garment_gcn), trained without ground
  truth, shrink-wraps the garment onto the body; each wrapped vertex takes its nearest body point.

From the registration the garment gets Anny's skinning weights and re-poses with the body.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from meshreg.errors import MeshregError
from meshreg.garments import closest_surface_point

METHODS = ("closest", "nicp", "gcn")


@dataclasses.dataclass
class GarmentRegistration:
    """face_ids (G,), bary (G, 3): each garment vertex's body point; points (G, 3) those points;
    weights (G, J) Anny skinning weights transferred through them."""

    method: str
    face_ids: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    weights: np.ndarray
    seconds: float


def register_garment(garment_vertices: np.ndarray, garment_faces: np.ndarray, body_vertices: np.ndarray,
                     body_faces: np.ndarray, method: str = "gcn") -> GarmentRegistration:
    """Register a garment (G, 3), (H, 3) to an Anny-topology body (V, 3), (F, 3), both in metres."""
    from meshreg.skinning import transfer_weights

    if method not in METHODS:
        raise MeshregError(f"unknown garment method '{method}'; choose one of {', '.join(METHODS)}")
    t = time.perf_counter()
    if method == "closest":
        src = garment_vertices
    elif method == "gcn":
        from meshreg.garment_gcn import Sample, load_model, predict

        src = predict(load_model(), Sample(garment_vertices, garment_faces, body_vertices, body_faces), snap=False)
    else:
        from meshreg import prepare
        from meshreg.align import Similarity
        from meshreg.api import run_nicp
        from meshreg.methods.nicp import NicpOptions
        from meshreg.scan import Scan
        from meshreg.template import Template

        # garment and body share one frame already: no pre-alignment (identity), straight to NICP
        target = prepare.prepare_target(Scan(points=body_vertices, faces=body_faces), prepare.frame_for("m", "z"),
                                        remove_floor=False, rng=np.random.default_rng(0))
        src = run_nicp(Template(garment_vertices, garment_faces, name="garment"), target, Similarity(1.0, np.eye(3), np.zeros(3)),
                       NicpOptions(), None)[0]
    tri, bary, pts = closest_surface_point(body_vertices, body_faces, src)
    return GarmentRegistration(method, tri, bary, pts, transfer_weights(tri, bary, body_faces), time.perf_counter() - t)


def repose_garment(garment_vertices: np.ndarray, reg: GarmentRegistration, from_params, to_params) -> np.ndarray:
    """(G, 3) the garment moved from the body pose of ``from_params`` to ``to_params`` (AnnyParams),
    canonical metres."""
    from meshreg.skinning import bone_transforms, repose

    return repose(garment_vertices, reg.weights, bone_transforms(from_params), bone_transforms(to_params))


def inside_fraction(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray, tolerance: float = 0.0) -> float:
    """Fraction of points (P, 3) inside the body: behind the face normal of their nearest body point
    by more than ``tolerance`` metres."""
    from meshreg.geometry import face_normals

    tri, _, cp = closest_surface_point(body_vertices, body_faces, points)
    return float((((points - cp) * face_normals(body_vertices, body_faces)[tri]).sum(1) < -tolerance).mean())


def correspondence_error_mm(reg: GarmentRegistration, garment) -> np.ndarray:
    """(G,) distance in mm from each registered body point to the garment's true body point."""
    return np.linalg.norm(reg.points - garment.gt, axis=1) * 1000
