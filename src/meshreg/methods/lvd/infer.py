"""LVD inference: the shipped model, and the descent on a prepared target.

The descent runs on the decimated working template (a few thousand points of the template surface,
each with its own rest-position encoding), is carried to every vertex through the barycentric
embedding, and finishes with a few full-resolution iterations.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from meshreg.methods.lvd.model import LVD, LvdConfig, distance_grid, normalise

MODELS = Path(__file__).resolve().parents[2] / "models"
WEIGHTS = MODELS / "lvd_anny.safetensors"
SHIPPED = {"anny": WEIGHTS, "anny-hand": MODELS / "lvd_hand.safetensors"}  # template name -> weights


def template_rest(kind: str) -> np.ndarray:
    """(V, 3) rest vertices of the template a scan model of this kind ("scan", "hand") is for."""
    from meshreg.template import load_template

    return load_template("anny-hand" if kind == "hand" else "anny").vertices


@functools.lru_cache(maxsize=4)
def load_model(path: str | None = None, template: str = "anny") -> LVD:
    """The LVD model from a verified safetensors file (default: the one shipped for ``template``,
    "anny" or "anny-hand"); the card's training kind says which template's vertices it predicts."""
    from meshreg.weights import load_weights

    tensors, card = load_weights(path or SHIPPED[template])
    model = LVD(template_rest(card.get("train_config", {}).get("kind", "scan")), LvdConfig(**card["model_config"]))
    model.load_state_dict(tensors)
    return model.eval()


DESCENT_ITERS = 9  # measured: the bench error is lowest after 8-9 iterations, then drifts up ~5 mm


def predict(model: LVD, target_points: np.ndarray, template, working_vertices: int = 2500, full_iters: int = 3,
            trajectory: bool = False, iters: int = DESCENT_ITERS):
    """LVD's fit of ``template`` (Anny, rest) to target points (N, 3) in canonical metres.

    ``iters`` coarse iterations (or fewer, once the mean step is below the tolerance), then
    ``full_iters`` at full resolution. Returns vertices (V, 3) canonical metres, confidence (V,)
    in [0, 1], info dict (with
    ``trajectory``: the full-resolution vertices (V, 3) after every iteration, if asked).
    """
    cfg = model.cfg
    pn, centre = normalise(target_points, cfg)
    grid = torch.from_numpy(distance_grid(pn, cfg))[None]
    with torch.no_grad():
        vols = model.encoder(grid)
        coarse = template.coarse(working_vertices)
        rest_c = torch.as_tensor(coarse.vertices_for(template.vertices), dtype=torch.float32)
        traj_c, traj_f = ([], []) if trajectory else (None, None)
        xc, _, hist = model.descend(vols, model.encode_rest(rest_c), iters=iters, trajectory=traj_c)
        x0 = torch.as_tensor(coarse.upsample(xc.numpy()), dtype=torch.float32)
        x, last, hist_f = model.descend(vols, model.rest_enc, x0=x0, iters=full_iters, tol=0.0, trajectory=traj_f)
    verts = x.numpy().astype(np.float64) * cfg.extent + centre
    info = {"iterations": len(hist), "mean_step": hist + hist_f, "full_iterations": len(hist_f)}
    if trajectory:
        info["trajectory"] = [coarse.upsample(t.numpy()) * cfg.extent + centre for t in traj_c] + \
                             [t.numpy() * cfg.extent + centre for t in traj_f]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(target_points).query(verts, workers=-1)
    step_m = last.numpy() * cfg.extent
    conf = np.exp(-((d / 0.03) ** 2)) * np.exp(-((step_m / 0.01) ** 2))
    return verts, conf, info


def reference_prediction(model: LVD, count: int = 16, rest: np.ndarray | None = None) -> np.ndarray:
    """(count, 3) descent result for a fixed input (the template's own rest vertices (V, 3) as the
    scan; default Anny's body), recorded in the model card so a loaded model can be checked against it."""
    from meshreg import body

    pn, _ = normalise(body.rest_vertices() if rest is None else rest, model.cfg)
    grid = torch.from_numpy(distance_grid(pn, model.cfg))[None]
    with torch.no_grad():
        x, _, _ = model.descend(model.encoder(grid), model.rest_enc[:count], iters=5, tol=0.0)
    return x.numpy()


def predict_target(model: LVD, target, template, **kwargs):
    """:func:`predict` on a prepared target (:class:`meshreg.prepare.Target`); where it has clusters kept apart
    from its main surface (``target.apart``: a body part seen apart, or an object beside the body), on all its
    points and on the main surface alone, the prediction whose vertices explain all the points better
    (``fit_score``) kept, its info's ``points`` naming which (measured on 2 hand views: the hand's points kept
    apart helped, 29.2 -> 16.5 mm; on a full scan a ball beside the body threw LVD off; BENCHMARKS "Session 38")."""
    inputs = target.lvd_inputs()
    if len(inputs) == 1:
        return predict(model, target.points, template, **kwargs)
    from meshreg.api import fit_score

    tries = [(name, predict(model, pts, template, **kwargs)) for name, pts in inputs.items()]
    name, best = min(tries, key=lambda t: fit_score(t[1][0], target.points))
    best[2]["points"] = name
    return best
