"""Measurements of the implicit-shape tools (issue 5), shared by ``meshreg sdf bench``,
``meshreg sdf space`` and ``benchmarks/sdf_eval.py``.

* single fits: the seed's ellipsoid (0.29, 0.12, 0.12) from 2,000 points, semi-axes error (%);
  metaballs from 5,000 points, Chamfer as % of the bounding-box diagonal;
* shape spaces: Chamfer (% of diagonal) of the decoded training shapes and of held-out shapes
  reconstructed by test-time optimisation (auto-decoder) or by the encoder (PointNet, and PointNet
  followed by optimisation).
"""
from __future__ import annotations

import time

import numpy as np

from meshreg import geometry, synth

AXES = np.array([0.29, 0.12, 0.12])


def ellipsoid_fit(seed: int, normals: bool = True, encoding: str = "siren", orient: bool = True) -> dict:
    from meshreg.sdf import SdfOptions, extract_mesh, fit_sdf, semi_axes

    v, f = synth.ellipsoid(tuple(AXES))
    rng = np.random.default_rng(seed)
    pts, fid, _ = geometry.sample_surface(v, f, 2000, rng)
    t = time.perf_counter()
    field = fit_sdf(pts, geometry.face_normals(v, f)[fid] if normals else None, SdfOptions(encoding=encoding, seed=seed, orient=orient))
    mv, mf = extract_mesh(field, 96)
    ax = semi_axes(mv)
    ref, rfid, _ = geometry.sample_surface(v, f, 20000, rng)
    nc = normal_consistency(ref, geometry.face_normals(v, f)[rfid], mv, mf)
    return {"shape": "ellipsoid", "encoding": encoding, "normals": normals if normals or not orient else "estimated", "seed": seed,
            "semi_axes": ax.round(4).tolist(), "normal_consistency": nc,
            "max_axis_error_pct": float((np.abs(ax - AXES) / AXES).max() * 100), "seconds": time.perf_counter() - t}


def metaball_fit(seed: int, encoding: str = "siren") -> dict:
    from meshreg.sdf import SdfOptions, extract_mesh, fit_sdf

    mv0, mf0 = synth.metaballs(seed)
    rng = np.random.default_rng(seed)
    pts, fid, _ = geometry.sample_surface(mv0, mf0, 5000, rng)
    t = time.perf_counter()
    field = fit_sdf(pts, geometry.face_normals(mv0, mf0)[fid], SdfOptions(encoding=encoding, seed=seed))
    mv, mf = extract_mesh(field, 96)
    ref, rfid, _ = geometry.sample_surface(mv0, mf0, 20000, rng)
    return {"shape": "metaballs", "encoding": encoding, "normals": True, "seed": seed,
            "chamfer_pct_diag": chamfer_pct(ref, mv, mf),
            "normal_consistency": normal_consistency(ref, geometry.face_normals(mv0, mf0)[rfid], mv, mf),
            "seconds": time.perf_counter() - t}


def normal_consistency(reference: np.ndarray, reference_normals: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> float:
    """Mean |cos| between the normals of reference points (N, 3) and of their nearest points on a
    mesh, both ways (1: the surfaces' orientations agree everywhere)."""
    from scipy.spatial import cKDTree

    got, fid, _ = geometry.sample_surface(vertices, faces, 20000, np.random.default_rng(0))
    gn = geometry.face_normals(vertices, faces)[fid]
    a = np.abs((reference_normals * gn[cKDTree(got).query(reference)[1]]).sum(1)).mean()
    b = np.abs((gn * reference_normals[cKDTree(reference).query(got)[1]]).sum(1)).mean()
    return float((a + b) / 2)


def chamfer_pct(reference: np.ndarray, vertices: np.ndarray, faces: np.ndarray | None) -> float:
    """Chamfer between reference surface points (N, D) and a decoded mesh (3D) or contour (2D,
    faces None), as % of the reference's bounding-box diagonal."""
    from meshreg.sdf import chamfer

    got = vertices if faces is None else geometry.sample_surface(vertices, faces, 20000, np.random.default_rng(0))[0]
    return chamfer(reference, got) / float(np.linalg.norm(np.ptp(reference, axis=0))) * 100


def space_errors(space, data: dict, train: bool, resolution: int = 64, limit: int = 10) -> dict:
    """Chamfer % per shape of ``data`` (a family_dataset): the training codes (train=True) or
    held-out reconstructions, per reconstruction mode."""
    from meshreg.errors import MeshregError
    from meshreg.sdf_space import decode_mesh, fit_code

    def err(z, k):
        try:
            return chamfer_pct(data["dense"][k], *decode_mesh(space, z, resolution))
        except MeshregError:  # no surface at all
            return float("inf")

    n = min(limit, len(data["dense"]))
    if train:
        return {"train": [err(space.codes[k], k) for k in range(n)]}
    out, secs = {}, {}
    for k in range(n):
        modes = {}
        if space.encoder is not None:
            t = time.perf_counter()
            z = space.encode(data["surface"][k])
            modes["encoder"] = (z, time.perf_counter() - t)
            t = time.perf_counter()
            modes["encoder+optimisation"] = (fit_code(space, data["samples"][k], data["distances"][k], init=z), time.perf_counter() - t)
        else:
            t = time.perf_counter()
            modes["optimisation"] = (fit_code(space, data["samples"][k], data["distances"][k]), time.perf_counter() - t)
        for m, (z, s) in modes.items():
            out.setdefault(m, []).append(err(z, k))
            secs.setdefault(m, []).append(s)
    return {**out, "seconds": {m: float(np.median(s)) for m, s in secs.items()}}


def summarise(errors: dict) -> dict:
    return {m: {"median_pct": float(np.median(v)), "max_pct": float(np.max(v))} for m, v in errors.items() if m != "seconds"}


def train_family_space(family: str, shapes: int = 50, encoder: str = "autodecoder", steps: int = 1500, seed: int = 0,
                       held_out: int = 5, progress: bool = False, max_seconds: float | None = None):
    """Train a space on ``shapes`` shapes of ``family`` (seed) and measure it on ``held_out`` shapes
    of another seed. Returns (space, report dict)."""
    from meshreg.shape_families import family_dataset
    from meshreg.sdf_space import SpaceOptions, train_space

    t = time.perf_counter()
    data = family_dataset(family, shapes, seed)
    prep = time.perf_counter() - t
    space = train_space(data["surface"], data["normals"], data["samples"], data["distances"],
                        SpaceOptions(encoder=encoder, steps=steps, seed=seed, max_seconds=max_seconds), family, progress)
    report = {"family": family, "encoder": encoder, "shapes": shapes, "steps": steps, "data_seconds": round(prep, 1),
              "train_seconds": round(space.seconds, 1), "final_loss": space.history[-1]["loss"],
              "train_chamfer": summarise(space_errors(space, data, True))["train"]}
    if held_out:
        held = space_errors(space, family_dataset(family, held_out, seed + 1), False)
        report["held_out_chamfer"] = summarise(held)
        report["held_out_seconds"] = held["seconds"]
    return space, report


def run(quick: bool = True, progress: bool = False) -> dict:
    """The bench: single fits and shape spaces (see the module docstring)."""
    fits = []
    for seed in range(1 if quick else 3):
        fits.append(ellipsoid_fit(seed))
        if not quick:
            fits += [ellipsoid_fit(seed, normals=False), ellipsoid_fit(seed, normals=False, orient=False),
                     ellipsoid_fit(seed, encoding="fourier")]
    for seed in range(1 if quick else 2):
        fits.append(metaball_fit(seed))
        if not quick:
            fits.append(metaball_fit(seed, "fourier"))
    spaces = []
    plan = [("ellipsoid", "autodecoder", 500)] if quick else \
        [(fam, enc, 1500) for fam in ("ellipsoid", "anny") for enc in ("autodecoder", "pointnet")] + [("bezier", "autodecoder", 1500)]
    for fam, enc, steps in plan:
        spaces.append(train_family_space(fam, 50, enc, steps, held_out=3 if quick else 5, progress=progress)[1])
    ell = [r["max_axis_error_pct"] for r in fits if r["shape"] == "ellipsoid" and r["normals"] is True and r["encoding"] == "siren"]
    meta = [r["chamfer_pct_diag"] for r in fits if r["shape"] == "metaballs" and r["encoding"] == "siren"]
    targets = {"ellipsoid_semi_axes_within_2pct": max(ell) <= 2.0, "metaballs_chamfer_within_1pct_diag": max(meta) <= 1.0,
               "space_of_50_trains_within_10_min": all(s["train_seconds"] + s["data_seconds"] <= 600 for s in spaces)}
    return {"quick": quick, "fits": fits, "spaces": spaces, "targets": targets}
