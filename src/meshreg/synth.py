"""Synthetic ground truth: Anny bodies turned into scans, plus simple shape families.

Every case carries ``gt``: the posed template vertices (V, 3) in the scan's own units and
frame, in template order, so any registration can be scored vertex by vertex.
"""
from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np

from meshreg import geometry
from meshreg.prepare import UNIT_SCALE
from meshreg.scan import Scan

KINDS = ("points", "mesh", "partial", "booth")
BOOTH_CAMERAS = 8  # kind "booth": horizontal orthographic cameras evenly around the body
BOOTH_MIN_COS = 0.4  # ... each seeing the surface only within 66 degrees of face-on


@dataclasses.dataclass
class SynthCase:
    """A scan with ground truth. scan: in its own units/frame; gt: (V, 3) same frame."""

    name: str
    scan: Scan
    gt: np.ndarray
    meta: dict
    landmarks: list | None = None
    template_faces: np.ndarray | None = None


@dataclasses.dataclass
class SynthOptions:
    kind: str = "points"  # points | mesh | partial | booth (what 8 cameras around the body see)
    n_points: int = 60_000
    wideness: float = 0.0  # 0 rest pose, ~0.35 everyday, 1.0 wide
    random_phenotype: bool = True
    noise_mm: float = 2.0
    yaw_deg: float | None = 0.0  # None: random
    offset_m: float = 0.0  # random translation of at most this size
    floor: bool = False
    stray: int = 0  # stray points
    units: str = "m"  # m | cm | mm | in
    normals: bool = True
    n_landmarks: int = 0
    mesh_detail: int = 1  # kind "mesh": midpoint subdivisions after the simplification (each x4 the triangles)
    camera_m: float = 0.0  # kind "partial": 0, an orthographic camera; > 0, a pinhole camera (a depth sensor) this far from the body
    stance: str = ""  # a structured pose of poses.STANCES instead of the sampler's; wideness > 0 adds a sampled pose to it
    landmark_noise_mm: float = 5.0


def body_case(seed: int, opts: SynthOptions, name: str | None = None) -> SynthCase:
    """An Anny body with random phenotype and pose, turned into a scan."""
    from meshreg import body, poses

    rng = np.random.default_rng(seed)
    ph = rng.uniform(0.0, 1.0, size=(1, 6)) if opts.random_phenotype else np.full((1, 6), 0.5)
    angles = poses.stance_angles(opts.stance, ph[0]) if opts.stance else {}
    if opts.wideness > 0:  # the sampler's pose, added to the stance's
        for bone, rv in poses.sample_pose_angles(rng, opts.wideness).items():
            angles[bone] = angles.get(bone, 0.0) + rv
    pose = poses.angles_to_pose(angles, body.bone_labels()) if angles else None
    verts = body.pose_bodies(ph, pose)[0]  # (V, 3) metres, z up
    faces = body.faces()
    yaw = rng.uniform(-180, 180) if opts.yaw_deg is None else opts.yaw_deg
    c, s = np.cos(np.deg2rad(yaw)), np.sin(np.deg2rad(yaw))
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    offset = rng.uniform(-1, 1, 3) * opts.offset_m
    verts = verts @ rot.T + offset
    pts, nrm, f_out, eye = _scan_geometry(verts, faces, opts, rng)
    if opts.floor:
        pts, nrm = _add_floor(pts, nrm, verts, rng)
    if opts.stray:
        lo, hi = verts.min(0) - 0.3, verts.max(0) + 0.3
        sp = rng.uniform(lo, hi, size=(opts.stray, 3))
        pts = np.vstack([pts, sp])
        nrm = None if nrm is None else np.vstack([nrm, geometry._normalise(rng.normal(size=sp.shape))])
    scale = 1.0 / UNIT_SCALE[opts.units]
    landmarks = None
    if opts.n_landmarks:
        idx = landmark_vertices(opts.n_landmarks)
        noise = rng.normal(size=(len(idx), 3)) * opts.landmark_noise_mm / 1000 / np.sqrt(3)
        landmarks = [{"vertex": int(i), "point": ((verts[i] + e) * scale).tolist()} for i, e in zip(idx, noise)]
    scan = Scan(points=pts * scale, normals=None if (nrm is None or not opts.normals) else nrm, faces=f_out)
    meta = {
        "seed": seed,
        "phenotype": dict(zip(body.phenotype_labels(), ph[0].round(4).tolist())),
        "yaw_deg": float(yaw),
        "offset": offset.tolist(),
        "units": opts.units,
        **({} if eye is None else {"camera_eye": (eye * scale).tolist()}),  # a depth camera's, in the scan's units and frame
        **{k: v for k, v in dataclasses.asdict(opts).items() if k not in ("units", "yaw_deg", "offset_m")},
    }
    return SynthCase(name or f"body_{seed}", scan, verts * scale, meta, landmarks, faces)


def _scan_geometry(verts, faces, opts: SynthOptions, rng):
    """(points (N, 3), normals (N, 3) or None, faces (F, 3) or None, a depth camera's eye (3,) or None), metres."""
    noise = opts.noise_mm / 1000.0
    eye = None
    if opts.kind == "mesh":
        import fast_simplification
        import trimesh

        v, f = fast_simplification.simplify(verts, faces, target_reduction=0.7)
        v, f = np.asarray(v), np.asarray(f)
        for _ in range(opts.mesh_detail):
            v, f = trimesh.remesh.subdivide(v, f)
        v = v + rng.normal(size=v.shape) * noise / np.sqrt(3)
        return np.asarray(v, np.float64), None, np.asarray(f, np.int64), None
    n = opts.n_points if opts.kind == "points" else opts.n_points * 3
    pts, fid, _ = geometry.sample_surface(verts, faces, n, rng)
    nrm = geometry.face_normals(verts, faces)[fid]
    if opts.kind in ("partial", "booth"):
        if opts.kind == "partial":
            azimuth = rng.uniform(-180, 180)
            if opts.camera_m > 0:  # at the height of the body's centre (a tripod at ~1 m), facing it
                keep = visible_from_point(pts, nrm, verts.mean(axis=0), azimuth, opts.camera_m)
                eye = eye_at(verts.mean(axis=0), azimuth, opts.camera_m)
            else:
                keep = visible_from(pts, nrm, azimuth)
        else:  # a booth scanner: cameras around the body, none seeing at grazing angles, so the soles, the
            # top of the head and the occluded parts (armpits, crotch, between the legs) are missing
            step = 360.0 / BOOTH_CAMERAS
            first = rng.uniform(0, step)
            keep = np.zeros(len(pts), bool)
            for k in range(BOOTH_CAMERAS):
                keep |= visible_from(pts, nrm, first + step * k, min_cos=BOOTH_MIN_COS)
        pts, nrm = pts[keep], nrm[keep]
        if len(pts) > opts.n_points:
            sel = rng.choice(len(pts), opts.n_points, replace=False)
            pts, nrm = pts[sel], nrm[sel]
    pts = pts + rng.normal(size=pts.shape) * noise / np.sqrt(3)
    return pts, nrm, None, eye


def visible_from(points, normals, azimuth_deg: float, pixel: float = 0.008, min_cos: float = 0.05) -> np.ndarray:
    """(N,) bool: points seen by an orthographic camera looking horizontally from ``azimuth``.

    A z-buffer over ``pixel``-sized cells keeps the front-most points of each cell, of those the
    ones facing the camera (cosine above ``min_cos``).
    """
    a = np.deg2rad(azimuth_deg)
    view = np.array([np.cos(a), np.sin(a), 0.0])  # camera direction of gaze is -view
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    return geometry.visible_from(points, normals, view, right, np.array([0.0, 0.0, 1.0]), pixel, min_cos)


def visible_from_point(points, normals, centre, azimuth_deg: float, distance: float, pixel: float = 0.008,
                       min_cos: float = 0.05) -> np.ndarray:
    """(N,) bool: points seen by a pinhole camera ``distance`` (m) from ``centre`` (3,) horizontally along
    ``azimuth``, looking at it: a z-buffer over image cells ``pixel`` wide at ``distance`` (rays through
    the camera's eye, not parallel lines), keeping the nearest points of each cell, of those the ones
    facing the camera (cosine with their ray above ``min_cos``)."""
    a = np.deg2rad(azimuth_deg)
    back = np.array([np.cos(a), np.sin(a), 0.0])  # from the centre toward the camera
    eye = eye_at(centre, azimuth_deg, distance)
    right, up = np.array([-np.sin(a), np.cos(a), 0.0]), np.array([0.0, 0.0, 1.0])
    return geometry.visible_from(points, normals, back, right, up, pixel, min_cos, eye=eye, focal=distance)


def eye_at(centre, azimuth_deg: float, distance: float) -> np.ndarray:
    """(3,) the eye of :func:`visible_from_point`'s camera: ``distance`` from ``centre`` (3,) horizontally along ``azimuth``."""
    a = np.deg2rad(azimuth_deg)
    return np.asarray(centre, np.float64) + distance * np.array([np.cos(a), np.sin(a), 0.0])


def _add_floor(pts, nrm, verts, rng, density=20000):
    z0 = verts[:, 2].min() - 0.002
    c = verts[:, :2].mean(0)
    fl = np.c_[c + rng.uniform(-1.2, 1.2, size=(density, 2)), np.full(density, z0)]
    fl[:, 2] += rng.normal(size=density) * 0.001
    far = np.linalg.norm(fl[:, None, :2] - verts[None, ::50, :2], axis=2).min(1) > 0.01
    fl = fl[far]
    fn = np.tile([0, 0, 1.0], (len(fl), 1))
    return np.vstack([pts, fl]), (None if nrm is None else np.vstack([nrm, fn]))


@functools.lru_cache(maxsize=8)
def landmark_vertices(count: int = 24) -> np.ndarray:
    """Well-spread template vertex indices (farthest-point sampling, fixed start)."""
    from meshreg import body

    v = body.rest_vertices()
    chosen = [int(np.argmax(v[:, 2]))]
    d = np.linalg.norm(v - v[chosen[0]], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, np.linalg.norm(v - v[nxt], axis=1))
    return np.array(chosen)


# ---- simple families from the seeds (generic templates) ---------------------------------


def ellipsoid(axes=(0.29, 0.12, 0.12), subdivisions: int = 4):
    """An ellipsoid mesh: vertices (V, 3), faces (F, 3), from a unit icosphere."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(sphere.vertices) * np.asarray(axes), np.asarray(sphere.faces, np.int64)


def ellipsoid_case(seed: int, template_axes=(0.29, 0.12, 0.12), n_points: int = 20000, noise=0.0005):
    """Scan of a random ellipsoid; gt maps template vertex i to its axis-scaled position."""
    rng = np.random.default_rng(seed)
    axes = np.asarray(template_axes) * rng.uniform(0.7, 1.3, 3)
    tv, tf = ellipsoid(template_axes)
    gt = tv / np.asarray(template_axes) * axes
    pts, fid, _ = geometry.sample_surface(gt, tf, n_points, rng)
    pts += rng.normal(size=pts.shape) * noise
    return SynthCase(f"ellipsoid_{seed}", Scan(points=pts), gt, {"axes": axes.tolist()}, None, tf)


def metaball_field(p, centres, sizes, goo: float = 2.0):
    """The seed's potential sum_n s_n / ||m_n - p||^g at points p (P, 3)."""
    d = np.linalg.norm(p[:, None, :] - centres[None], axis=2)
    return (sizes[None] / np.maximum(d, 1e-9) ** goo).sum(axis=1)


def metaballs(seed: int, k: int = 4, goo: float = 2.0, threshold: float = 1.0, resolution: int = 64):
    """A metaball surface {field = threshold} as a mesh (V, 3), (F, 3), by marching cubes."""
    from skimage.measure import marching_cubes

    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.25, 0.25, size=(k, 3))
    sizes = rng.uniform(0.01, 0.03, size=k)
    lo, hi = centres.min(0) - 0.4, centres.max(0) + 0.4
    axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    field = metaball_field(grid, centres, sizes, goo).reshape((resolution,) * 3)
    verts, faces, _, _ = marching_cubes(field, level=threshold, spacing=tuple((hi - lo) / (resolution - 1)))
    return verts + lo, faces[:, ::-1].astype(np.int64)


def write_case(case: SynthCase, out_dir: str | Path, fmt: str = "ply") -> dict:
    """Write scan.<fmt>, gt.npy, meta.json and landmarks.json (if any). Returns the paths."""
    from meshreg.io_utils import save_json, save_npy
    from meshreg.scan import save_scan

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scan_path = out / f"scan.{fmt}"
    save_scan(scan_path, case.scan.points, case.scan.normals, case.scan.faces)
    save_npy(out / "gt.npy", case.gt)
    save_json(out / "meta.json", {"name": case.name, **case.meta})
    paths = {"scan": str(scan_path), "gt": str(out / "gt.npy"), "meta": str(out / "meta.json")}
    if case.landmarks:
        save_json(out / "landmarks.json", case.landmarks)
        paths["landmarks"] = str(out / "landmarks.json")
    return paths
