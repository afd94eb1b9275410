"""From a raw :class:`Scan` to a registration target in metres, z up, cleaned and downsampled.

Every transform is recorded in a :class:`Frame` so results go back to the scan's own
units and frame with :meth:`Frame.to_scan`.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy.spatial import cKDTree

from meshreg import geometry
from meshreg.errors import MeshregError
from meshreg.scan import Scan

UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}  # metres per unit
AUTO_UNITS = ("m", "cm", "mm")  # what units="auto" chooses among (not inches: a child scanned in cm is as long in inches as an adult)
UP_AXES = ("z", "y", "x", "-z", "-y", "-x")
UP_CHOICES = ("auto",) + UP_AXES
MESH_WINDING_DISAGREEMENT = 0.05  # above this share of shared edges run the same way by both faces, a mesh's normals are estimated as a point cloud's
MESH_NORMALS = "pca"  # a mesh scan's normals: "pca" (of its samples, on the side of MESH_SIDE_RINGS-smoothed vertex normals) or "faces"
MESH_SIDE_RINGS = 24  # geometry.smoothed_vertex_normals' iterations: ~5 edges deep (measured on a dense noisy mesh: 16-64 alike)
UP_RATIO = 0.95  # a horizontal axis at least this long relative to z makes the scan's up axis doubtful (see up_candidates)


@dataclasses.dataclass
class Frame:
    """canonical = rotation @ (scale * p); scan = (rotation.T @ canonical) / scale."""

    scale: float
    rotation: np.ndarray  # (3, 3)
    units: str
    up: str

    def to_canonical(self, p: np.ndarray) -> np.ndarray:
        return (self.scale * np.asarray(p)) @ self.rotation.T

    def to_scan(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p) @ self.rotation) / self.scale

    def vectors_to_canonical(self, n: np.ndarray) -> np.ndarray:
        return np.asarray(n) @ self.rotation.T


@dataclasses.dataclass
class Target:
    """A registration target in the canonical frame.

    points: (N, 3) metres; normals: (N, 3) unit, oriented; border: (N,) bool;
    removed: how many raw points the cleaning dropped, by reason; kept_raw: (K,) indices of the
    raw scan points that survived cleaning (point clouds; None for meshes, which are resampled);
    outward: (N, 3) at each border point the unit tangent pointing out of the surface
    (:func:`meshreg.geometry.border_outward`), zero elsewhere; normals_flipped: the scan's normals
    (a mesh's from its faces' winding, or a point cloud's own) pointed inward and were turned round;
    apart: (N,) bool, the points of the small clusters kept apart from the main surface (:func:`_stray_mask`),
    None where there are none; eye: (3,) the depth camera's eye where the caller gave it (``camera_eye``, canonical
    metres), None where it is found from the scan (:attr:`camera`); walls: [(M, 3)] the points removed as walls or floor
    seen behind or under the body, one array per plane (:func:`_wall_mask`), None where there are none
    (:func:`up_candidates` reads them).
    """

    points: np.ndarray
    normals: np.ndarray
    border: np.ndarray
    frame: Frame
    removed: dict
    n_raw: int
    kept_raw: np.ndarray | None = None
    outward: np.ndarray | None = None
    normals_flipped: bool = False
    apart: np.ndarray | None = None
    eye: np.ndarray | None = None
    walls: list | None = None

    @functools.cached_property
    def camera(self) -> geometry.Camera:
        """The camera a single view was taken from (:func:`meshreg.geometry.camera_of` all its points and normals),
        found once: what the refinement matches through, :func:`meshreg.api.view_score` judges through and the
        report names (they found it each on their own before, and on 1 of 24 dev depth views disagreed); the pinhole
        camera at :attr:`eye` where that was given (:func:`meshreg.geometry.camera_at`)."""
        if self.eye is not None:
            return geometry.camera_at(self.eye, self.points)
        return geometry.camera_of(self.normals, self.points)

    @property
    def main_points(self) -> np.ndarray:
        """(M, 3) the points without those kept ``apart``: what LVD sees (a body part the scan shows apart
        helps the fit, but an object beside the body, were it one, would throw LVD off; BENCHMARKS "Session 38")."""
        return self.points if self.apart is None else self.points[~self.apart]

    def lvd_inputs(self) -> dict:
        """The point sets LVD is tried on, by name: all the points, and where some are kept ``apart``, the main
        surface alone too (:func:`meshreg.methods.lvd.infer.predict_target`, the hybrid's first view)."""
        return {"all": self.points} if self.apart is None else {"all": self.points, "main surface": self.main_points}


def target_from_points(points: np.ndarray, normals: np.ndarray) -> Target:
    """A target of points (N, 3) and unit normals (N, 3) already in the canonical frame (metres,
    z up), as they are: no cleaning or downsampling; its border and outward directions as
    :func:`prepare_target` finds them."""
    points, normals = np.asarray(points, np.float64), np.asarray(normals, np.float64)
    border = geometry.border_points(points, normals)
    return Target(points=points, normals=normals, border=border, frame=frame_for("m", "z"), removed={},
                  n_raw=len(points), outward=_outward(points, normals, border))


def _outward(points: np.ndarray, normals: np.ndarray, border: np.ndarray) -> np.ndarray:
    """(N, 3) :func:`meshreg.geometry.border_outward` at the border points (N,) bool, zero elsewhere."""
    out = np.zeros_like(points)
    if border.any():
        out[border] = geometry.border_outward(points, normals, np.flatnonzero(border))
    return out


def up_rotation(up: str) -> np.ndarray:
    """(3, 3) rotation taking the scan's up axis to +z (y-up files: front +z goes to -y)."""
    if up not in UP_AXES:
        raise MeshregError(f"--up must be one of {', '.join(UP_CHOICES)}; got '{up}'")
    table = {
        "z": np.eye(3),
        "-z": np.diag([1.0, -1.0, -1.0]),
        "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
        "-y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
        "x": np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]]),
        "-x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
    }
    return table[up]


def up_candidates(points: np.ndarray, ratio: float = UP_RATIO, walls: list | None = None, floors: list | None = None) -> list[str]:
    """Up axes worth testing besides z for a cleaned body scan (N, 3) read z-up: both signs of each
    horizontal axis along which it is at least ``ratio`` times as long as along z (1st-99th
    percentile extents). A standing body is longest along its up axis: on 200 synthetic bodies (rest
    to the widest poses, any facing, full and single-view scans) z-up, 3 raise a doubt (the widest
    poses: the check costs time there, and z wins it); the same bodies in x- or y-up files, 399 of
    400 do. Also each signed horizontal axis along which the points, with one of the ``walls`` [(M, 3)] the cleaning removed
    (:attr:`Target.walls`), show a floor (:func:`floor_axes`, or ``floors`` where the caller has them), and not the
    opposite of one (the floor above the head)."""
    lo, hi = np.percentile(np.asarray(points, np.float64), [1, 99], axis=0)
    ext = hi - lo
    out = [a for i, name in ((0, "x"), (1, "y")) if ext[i] > ratio * ext[2] for a in (name, "-" + name)]
    floors = floor_axes(points, walls) if floors is None else floors
    upside_down = {a[1:] if a.startswith("-") else "-" + a for a in floors}  # a body stands on its floor, not under it
    kept = [a for a in out if a not in upside_down]
    return kept + [a for a in floors if a not in kept]


def floor_axes(points: np.ndarray, walls: list | None = None) -> list[str]:
    """The signed horizontal axes (of x, -x, y, -y) along which the points (N, 3), alone or with one of the planes the
    cleaning removed (``walls``, [(M, 3)]; a floor beside a wall looks no wider than what stands on it), show a floor
    under the body (:func:`floor_under`)."""
    pools = [points] + [np.vstack([points, w]) for w in (walls or [])]
    return [a for a in ("x", "-x", "y", "-y") if any(floor_under(p, a).any() for p in pools)]


def floor_under(points: np.ndarray, up: str) -> np.ndarray:
    """(N,) bool: the points (N, 3) on a floor under the body when read with ``up`` as the up axis (:func:`_floor_mask`).
    A floor names the up axis where a body's extents do not: a depth camera's view in the camera's own frame (y down)
    with the floor it sees is as long along x and z. On 94 prepared body scans without a floor (depth, full, stance and
    single views) read along each of x, -x, y, -y: no floor found; with one, along the file's up axis alone (session 52)."""
    pts = np.asarray(points, np.float64) @ up_rotation(up).T
    return _floor_mask(pts, float(np.ptp(pts, axis=0).max()))


def detect_units(points: np.ndarray, expected_size_m: float = 1.7) -> str:
    """Guess m, cm or mm from the largest extent, compared with the template's size."""
    extent = float(np.ptp(points, axis=0).max())
    best, best_err = None, np.inf
    for unit in AUTO_UNITS:
        s = UNIT_SCALE[unit]
        err = abs(np.log(extent * s / expected_size_m))
        if err < best_err:
            best, best_err = unit, err
    if best_err > np.log(20):
        raise MeshregError(
            f"scan extent {extent:g} fits none of m, cm, mm for a {expected_size_m:.2f} m template; pass --units (m, cm, mm, in)"
        )
    return best


def frame_for(units: str, up: str) -> Frame:
    """A Frame for explicit units (m, cm, mm, in) and up axis ("auto" reads as z here: the registration
    resolves it, :func:`meshreg.api.register`); rejects anything else."""
    up = "z" if up == "auto" else up
    if units not in UNIT_SCALE:
        raise MeshregError(f"--units must be one of auto, {', '.join(UNIT_SCALE)}; got '{units}'")
    return Frame(scale=UNIT_SCALE[units], rotation=up_rotation(up), units=units, up=up)


def make_frame(scan: Scan, units: str = "auto", up: str = "z", expected_size_m: float = 1.7) -> Frame:
    """The scan's Frame; ``auto`` units from its size, which must be plausible for the template."""
    if units == "auto":
        units = detect_units(scan.points, expected_size_m)
    frame = frame_for(units, up)
    size = float(np.ptp(scan.points, axis=0).max()) * UNIT_SCALE[units]
    if not (expected_size_m / 50 <= size <= expected_size_m * 50):
        raise MeshregError(
            f"scan is {size:g} m across in {units}, absurd for a {expected_size_m:.2f} m template; check --units"
        )
    return frame


def prepare_target(
    scan: Scan,
    frame: Frame,
    max_points: int = 40_000,
    max_clean_points: int = 1_000_000,
    remove_floor: bool = True,
    remove_outliers: bool = True,
    rng: np.random.Generator | None = None,
    camera_eye=None,
) -> Target:
    """Canonical frame, floor and stray-point removal, downsampling, normals and borders.

    Point clouds larger than ``max_clean_points`` are first thinned to a random subset of that
    size (the surface stays far denser than the ``max_points`` the fit uses). ``camera_eye``: (3,) where the
    depth camera of a single view stood, in the scan's units and frame (:func:`camera_eye_of`); estimated normals
    are then turned toward it one by one (every point a camera sees faces it; refused where the surface then curves
    toward it, ``EYE_CONVEX``), and the scan's own are checked against it (refused where under ``EYE_FACING`` face it).
    """
    rng = np.random.default_rng(0) if rng is None else rng
    removed = {}
    n_raw = len(scan.points)
    raw_idx = None
    if scan.is_mesh:
        pts, normals, border = _mesh_samples(frame.to_canonical(scan.points), scan.faces, max_points, rng)
    else:
        raw_idx = np.arange(n_raw)
        if n_raw > max_clean_points:
            raw_idx = np.sort(rng.choice(n_raw, max_clean_points, replace=False))
            removed["thinned"] = int(n_raw - max_clean_points)
        pts = frame.to_canonical(scan.points[raw_idx])
        normals = None if scan.normals is None else geometry._normalise(frame.vectors_to_canonical(scan.normals[raw_idx]))
        border = None
    keep = np.ones(len(pts), dtype=bool)
    apart = np.zeros(len(pts), dtype=bool)
    wall_points = None
    size = float(np.ptp(pts, axis=0).max())
    if remove_floor:
        floor = _floor_mask(pts, size)
        planes = _wall_mask(pts, keep & ~floor)
        walls = planes > 0
        if walls.any() and not floor.any():  # a wall beside the floor hid it (it looked no wider than what stands on it)
            rest = np.flatnonzero(~walls)
            floor[rest[_floor_mask(pts[rest], size)]] = True
        removed["floor"] = int(floor.sum())
        keep &= ~floor
        if walls.any():
            removed["walls"] = int(walls.sum())
            keep &= ~walls
            wall_points = [pts[planes == i] for i in range(1, planes.max() + 1)]
    if remove_outliers:
        stray, apart = _stray_mask(pts, keep, size)
        removed["stray"] = int(stray.sum())
        keep &= ~stray
    pts = pts[keep]
    apart = apart[keep]
    normals = None if normals is None else normals[keep]
    border = None if border is None else border[keep]
    kept_raw = None if raw_idx is None else raw_idx[keep]
    if len(pts) < 50:
        raise MeshregError("fewer than 50 points are left after removing floor and stray points")
    if len(pts) > max_points:
        voxel = _voxel_for(pts, max_points)
        idx = geometry.voxel_downsample(pts, voxel)
        if len(idx) > max_points:
            idx = np.sort(rng.choice(idx, max_points, replace=False))
        pts = pts[idx]
        normals = None if normals is None else normals[idx]
        border = None if border is None else border[idx]
        apart = apart[idx]
    if scan.is_mesh and MESH_NORMALS == "pca" and normals is not None:  # the surface's normals at the scale of the points kept
        normals = geometry.oriented_pca_normals(pts, normals)
    estimated = normals is None or not np.isfinite(normals).all() or (np.linalg.norm(normals, axis=1) < 0.5).mean() > 0.01
    if estimated:
        normals = geometry.estimate_normals(pts)
    eye = None if camera_eye is None else camera_eye_of(camera_eye, frame, pts)
    if eye is not None and estimated:  # every point the camera saw faces it
        normals = np.where((np.einsum("nd,nd->n", normals, eye - pts) > 0)[:, None], normals, -normals)
        convex = geometry.convex_share(pts, normals)
        if convex < EYE_CONVEX:
            raise MeshregError(f"seen from the camera eye the scan's surface curves toward it ({100 * convex:.0f}% curves away; a "
                               "body seen by a camera: over half): is the eye on the scan's other side?")
    flipped = (eye is None or not estimated) and geometry.normals_inward(pts, normals)  # a mesh wound the other way, a scanner's inward normals
    if flipped:
        normals = -normals
    if eye is not None and not estimated:
        toward = float(np.mean(np.einsum("nd,nd->n", normals, eye - pts) > 0))
        if toward < EYE_FACING:
            raise MeshregError(f"only {100 * toward:.0f}% of the scan's normals face the camera eye (a depth camera's view: nearly all): "
                               "is the eye in the scan's units and frame?")
    if border is None:
        border = geometry.border_points(pts, normals)
    return Target(points=pts, normals=normals, border=border, frame=frame, removed=removed, n_raw=n_raw, kept_raw=kept_raw,
                  outward=_outward(pts, normals, border), normals_flipped=flipped, apart=apart if apart.any() else None, eye=eye,
                  walls=wall_points)


EYE_CLEARANCE_M = 0.1  # a given camera eye nearer than this to the scan's points is refused (a depth sensor sees from >= ~0.2 m)
EYE_FACING = 0.7  # ... and one that fewer than this share of the scan's own normals face (its depth views: 0.97-1.0)
EYE_CONVEX = 0.4  # ... or, the scan without normals, one its surface curves toward (convex share of normals turned to it). Measured
# without normals on 36 body depth views: from the true eye 0.53-0.84, from the eye mirrored through the points 0.18-0.47 (33 under 0.4)
EYE_SEEN = 0.55  # ... or from which fewer than this share of the points are front-most (seen_from_eye). Measured on
# prepared body scans: 36 depth views from their true eye 0.67-0.92; 20 full scans from an eye 2 m away 0.33-0.44


def camera_eye_of(camera_eye, frame: Frame, points: np.ndarray) -> np.ndarray:
    """(3,) canonical metres: a single view's camera eye given in the scan's units and frame (three finite numbers),
    checked against the canonical points (N, 3) it saw: at least ``EYE_CLEARANCE_M`` from all of them."""
    try:
        eye = np.asarray(camera_eye, np.float64).reshape(-1)
    except (TypeError, ValueError):
        eye = None
    if eye is None or eye.shape != (3,) or not np.isfinite(eye).all():
        raise MeshregError(f"the camera eye must be three finite numbers x, y, z; got {camera_eye!r}")
    eye = frame.to_canonical(eye)
    near = float(np.min(np.linalg.norm(points - eye, axis=1)))
    if near < EYE_CLEARANCE_M:
        raise MeshregError(f"the camera eye lies {100 * near:.0f} cm from the scan's points (at least {100 * EYE_CLEARANCE_M:.0f} cm "
                           "expected): is it in the scan's units and frame?")
    seen = seen_from_eye(points, eye)
    if seen < EYE_SEEN:
        raise MeshregError(f"{100 * (1 - seen):.0f}% of the scan's points lie behind others or behind the camera eye: "
                           "a camera there did not take this scan (one depth view)")
    return eye


def seen_from_eye(points: np.ndarray, eye: np.ndarray) -> float:
    """The share of points (N, 3) a pinhole camera at ``eye`` (3,) looking at their centroid has within 80 degrees of
    its axis and front-most in their image cells (:func:`meshreg.geometry.front_most`; cells 3 point spacings wide
    at the points' mean depth): all but grazing ones on a view that camera took, about half on a full scan."""
    camera = geometry.camera_at(eye, points)
    ray = points - eye
    depth = -(ray @ camera.view)
    ahead = depth > np.cos(np.radians(80.0)) * np.linalg.norm(ray, axis=1)
    if ahead.sum() < 10:
        return 0.0
    sample = points[:: max(1, len(points) // 5000)]
    spacing = float(np.median(cKDTree(sample).query(sample, k=2)[0][:, 1])) * np.sqrt(len(sample) / len(points))
    image = np.stack([ray[ahead] @ camera.right, ray[ahead] @ camera.up], axis=1) / depth[ahead, None] * depth[ahead].mean()
    front = geometry.front_most(image, -depth[ahead], 3.0 * max(spacing, 1e-6))
    return float(front.sum() / len(points))


def _voxel_for(pts: np.ndarray, count: int) -> float:
    """A voxel size giving about ``count`` occupied voxels on a surface."""
    tree_pts = pts[:: max(1, len(pts) // 20000)]
    d, _ = cKDTree(tree_pts).query(tree_pts, k=2)
    spacing = np.median(d[:, 1]) * np.sqrt(len(tree_pts) / len(pts))
    return float(spacing * np.sqrt(len(pts) / count))


def _mesh_samples(pts, faces, count, rng):
    """Mesh scan -> surface samples (count, 3), their normals from the faces (count, 3) or None where
    the faces wind inconsistently, and border flags (count,)."""
    faces = faces[np.ptp(pts[faces], axis=1).max(axis=1) > 0]  # drop faces collapsed to a point
    if len(faces) == 0:
        raise MeshregError("the mesh has only degenerate faces")
    n = max(count, 1)
    samples, fid, bary = geometry.sample_surface(pts, faces, n, rng)
    on_border = geometry.boundary_vertices(faces, len(pts))
    border = on_border[faces[fid]].any(axis=1)
    if geometry.winding_disagreement(faces) > MESH_WINDING_DISAGREEMENT:  # the faces' sides say nothing: as a point cloud's
        return samples, None, border
    if MESH_NORMALS == "pca":  # the side, for prepare_target's PCA normals
        side = geometry.smoothed_vertex_normals(pts, faces, MESH_SIDE_RINGS)
        normals = geometry._normalise(np.einsum("nk,nkd->nd", bary, side[faces[fid]]))
    else:
        normals = geometry.face_normals(pts, faces)[fid]
    return samples, normals, border


def _floor_mask(pts: np.ndarray, size: float) -> np.ndarray:
    """Points (N, 3) on a floor under the body (a plane within ~6 degrees of horizontal that spreads
    wider than the body above it), and any below it. The floor is looked for at the densest
    1%-of-size height among the lower half of the points (stray points below the floor cannot move
    it), then fitted as a plane to the points near that height, robustly; its thickness is their
    spread, so that only the soles' last few millimetres go with it. ``size``: the scan's extent, used
    only when smaller than that of its central 98%."""
    z = pts[:, 2]
    size = min(size, float(np.ptp(np.quantile(pts, [0.01, 0.99], axis=0), axis=0).max()))
    band = 0.01 * size
    nothing = np.zeros(len(pts), bool)
    if not size > 0:
        return nothing
    mid = float(np.median(z))
    counts, edges = np.histogram(z, bins=np.arange(max(z.min(), mid - 2 * size) - band, mid + 2 * band, band))
    j = int(np.argmax(counts))
    near = np.flatnonzero(np.abs(z - 0.5 * (edges[j] + edges[j + 1])) < 2 * band)
    if len(near) < 0.02 * len(pts):
        return nothing
    a = np.c_[pts[near, :2], np.ones(len(near))]
    inl = np.ones(len(near), bool)
    for _ in range(4):  # least squares on the inliers, the inliers by the residuals' robust spread
        coef = np.linalg.lstsq(a[inl], z[near][inl], rcond=None)[0]
        res = z[near] - a @ coef
        spread = 1.4826 * float(np.median(np.abs(res[inl])))
        tol = max(3.0 * spread, 0.001 * size)  # the plane's thickness
        inl = np.abs(res) < tol
        if inl.sum() < 3:
            return nothing
    h = z - pts[:, :2] @ coef[:2] - coef[2]  # height above the plane
    layer, above = np.abs(h) < tol, h > 0.1 * size
    flat = spread < 0.25 * band and np.linalg.norm(coef[:2]) < 0.1
    if not flat or layer.sum() < 0.02 * len(pts) or above.sum() < 10:
        return nothing
    # a floor reaches well beyond the horizontal footprint of what stands on it
    body_xy = pts[above, :2]
    c = np.median(body_xy, axis=0)
    r_body = np.quantile(np.linalg.norm(body_xy - c, axis=1), 0.98)
    r_layer = np.quantile(np.linalg.norm(pts[layer, :2] - c, axis=1), 0.9)
    if r_layer > 1.3 * r_body:
        return h < max(4.0 * spread, 0.002 * size)
    return nothing


STRAY_CLUSTER = 20  # points (of the up to 30,000 the graph is built on): a smaller cluster of the radius graph is stray
STRAY_SHARE = 0.001  # ... and so is one with less than this share of the largest cluster's points
STRAY_MAIN = 0.02  # a cluster under this share of the largest's points is kept apart from the main surface (Target.apart)


WALL_TOL_M = 0.015  # a wall's (or any background plane's) points lie within this of its plane (a depth sensor's noise)
WALL_AREA_M2 = 1.0  # ... and cover at least this much of it (plane_area); a body's flattest 3 cm slab covers far less
WALL_MIN_SHARE = 0.05  # ... with at least this share of the points
WALL_HORIZONTAL = np.cos(np.radians(10.0))  # ... and not horizontal (its normal within 10 degrees of z: a floor, left to _floor_mask)


def _wall_mask(pts: np.ndarray, keep: np.ndarray, planes: int = 2) -> np.ndarray:
    """(N,) int, 1 to ``planes`` for the points (N, 3), canonical metres, on each of up to ``planes`` large planes among
    those kept (``keep``, (N,) bool), 0 elsewhere: the
    walls or floor behind and under a body that a depth camera sees (a floor the z-up floor rule missed: a file read in
    the wrong frame). Planes are proposed by RANSAC on a fixed subsample (its own seed: the scan's generator is left
    alone), each through a point and two of its 40 nearest, and the 10 with the most points within ``WALL_TOL_M`` are
    refitted by least squares on their inliers (twice) in turn; the first not horizontal (``WALL_HORIZONTAL``) covering
    ``WALL_AREA_M2`` (:func:`plane_area`) is taken."""
    out = np.zeros(len(pts), dtype=np.int64)
    g = np.random.default_rng(0)
    for label in range(1, planes + 1):
        cand = np.flatnonzero(keep & (out == 0))
        if len(cand) < 1000:
            break
        sub = pts[cand[g.choice(len(cand), min(4000, len(cand)), replace=False)]].astype(np.float64)
        seeds = g.integers(0, len(sub), 300)
        _, nbr = cKDTree(sub).query(sub[seeds], k=40)
        pick = nbr[np.arange(300)[:, None], g.integers(1, 40, size=(300, 2))]
        a, b, c = sub[seeds], sub[pick[:, 0]], sub[pick[:, 1]]
        n = np.cross(b - a, c - a)
        ok = np.linalg.norm(n, axis=1) > 1e-12
        n = n[ok] / np.linalg.norm(n[ok], axis=1, keepdims=True)
        upright = np.abs(n[:, 2]) < WALL_HORIZONTAL  # floors are the floor rule's
        a, n = a[ok][upright], n[upright]
        if len(n) == 0:
            break
        counts = (np.abs(sub @ n.T - np.einsum("kd,kd->k", n, a)) < WALL_TOL_M).sum(axis=0)
        found = False
        for k in np.argsort(-counts)[:10]:
            if counts[k] < WALL_MIN_SHARE * len(sub):
                break
            centre, normal = a[k], n[k]
            for _ in range(2):  # least squares on the inliers
                inl = keep & (out == 0) & (np.abs((pts - centre) @ normal) < WALL_TOL_M)
                if inl.sum() < 3:
                    break
                centre = pts[inl].mean(axis=0)
                _, _, vt = np.linalg.svd(pts[inl] - centre, full_matrices=False)
                normal = vt[2]
            inl = keep & (out == 0) & (np.abs((pts - centre) @ normal) < WALL_TOL_M)
            if abs(normal[2]) > WALL_HORIZONTAL:  # a floor in this frame: the floor rule's (it keeps the soles)
                continue
            if inl.sum() >= 3 and plane_area(pts[inl] - centre, vt[:2]) >= WALL_AREA_M2:
                out[inl] = label
                found = True
                break
        if not found:
            break
    return out


def plane_area(offsets: np.ndarray, axes: np.ndarray, cell: float = 0.05) -> float:
    """m^2 a plane's points cover, their offsets (N, 3) from a point of it along its two ``axes`` (2, 3): the ``cell``-wide
    cells of its plane that are occupied along with all 8 neighbours (a wall fills its cells; a plane cutting a body
    meets its surface in strips one or two cells wide)."""
    from scipy.ndimage import binary_erosion

    ij = np.floor(offsets @ axes.T / cell).astype(np.int64)
    ij -= ij.min(axis=0)
    grid = np.zeros(tuple(ij.max(axis=0) + 1), dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    return float(binary_erosion(grid, structure=np.ones((3, 3), bool)).sum()) * cell**2


def _stray_mask(pts: np.ndarray, keep: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool twice: the points not connected to the main surface, small clusters of a radius graph (under
    ``STRAY_CLUSTER`` points or ``STRAY_SHARE`` of the largest), and those kept apart from it (clusters under
    ``STRAY_MAIN`` of the largest, :attr:`Target.apart`). Stray points lie apart, one to a few per cluster; a body part
    the scan shows apart from the rest (a single view's hand beyond its occluded wrist, a foot behind the
    other leg) is a cluster of its own of hundreds of points, 0.1-2% of the largest (measured on 48
    single views: 20 lost a hand, a foot or a piece of arm or torso, 27-881 points, when clusters under 2%
    were stray; and 3 of 28 cut scans, a hand beyond the cut forearm). Such a part can lie an arm's length from
    the rest (a hand at the end of an arm the view hides: 0.39 of the scan's extent), so a cluster's distance does
    not tell it from an object beside the body; a small object kept costs time, not accuracy (a 6 cm ball of
    400-700 points 15-60 cm beside a body: V2V within 0.2 mm, 10-15 -> 54-82 s on full scans; BENCHMARKS "Session 38")."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    idx = np.flatnonzero(keep)
    sub = idx if len(idx) <= 30000 else np.sort(np.random.default_rng(1).choice(idx, 30000, replace=False))
    p = pts[sub]
    tree = cKDTree(p)
    d, _ = tree.query(p, k=2, workers=-1)
    r = max(4.0 * np.median(d[:, 1]), 0.02 * size)
    pairs = tree.query_pairs(r, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
    n_comp, labels = connected_components(g, directed=False)
    sizes = np.bincount(labels)
    good = sizes[labels] >= max(STRAY_SHARE * sizes.max(), STRAY_CLUSTER)
    main = sizes[labels] >= STRAY_MAIN * sizes.max()
    # every point takes the verdict of its nearest subsample point
    dnn, nn = tree.query(pts[idx], k=1, workers=-1)
    mask, apart = np.zeros(len(pts), bool), np.zeros(len(pts), bool)
    mask[idx] = ~good[nn] | (dnn > r)
    apart[idx] = ~mask[idx] & ~main[nn]
    return mask, apart
