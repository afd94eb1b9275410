"""Synthetic images of bodies for single-image LVD (issue 9): a weak-perspective camera, a small
z-buffer rasteriser in numpy, and mask augmentation that imitates segmentation errors.

Frames. The body is in canonical metres, z up, its front toward -y. A view turns it by ``yaw``
about the vertical through its centre, then looks along +y: camera X = x (right), Y = z (up),
depth = y. The weak-perspective camera maps (X, Y) to normalised image coordinates
(u, v) = s * (X, Y) + (tx, ty) in [-1, 1] (v up); pixel column = (u + 1) / 2 * W and row =
(1 - v) / 2 * H, pixel centres at half-integers.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Camera:
    """Weak perspective: scale s (1/m), translation (tx, ty), yaw (degrees about z, applied to the
    body about ``centre`` (3,)), and the image size (H, W) in pixels."""

    s: float
    tx: float
    ty: float
    yaw: float
    centre: np.ndarray
    size: tuple

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) canonical points -> (P, 3) camera (X right, Y up, depth forward)."""
        a = np.deg2rad(self.yaw)
        rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        p = (np.asarray(points, np.float64) - self.centre) @ rot.T
        return np.stack([p[:, 0], p[:, 2], p[:, 1]], axis=1)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) pixel coordinates (column, row; continuous) and (P,) depth of canonical points (P, 3)."""
        c = self.to_camera(points)
        h, w = self.size
        u, v = self.s * c[:, 0] + self.tx, self.s * c[:, 1] + self.ty
        return np.stack([(u + 1) / 2 * w, (1 - v) / 2 * h], axis=1), c[:, 2]

    def as_dict(self) -> dict:
        return {"s": self.s, "tx": self.tx, "ty": self.ty, "yaw": self.yaw, "centre": self.centre.tolist(), "size": list(self.size)}


def framing_camera(vertices: np.ndarray, size=(128, 128), yaw: float = 0.0, fill: float = 0.85,
                   rng: np.random.Generator | None = None, jitter: float = 0.0) -> Camera:
    """A camera that fits the turned body into ``fill`` of the image (its taller side), centred;
    ``jitter`` > 0 varies scale by +-jitter and shifts by up to jitter of the half-image."""
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    cam = Camera(1.0, 0.0, 0.0, yaw, centre, tuple(size))
    c = cam.to_camera(vertices)
    h, w = size
    half = np.array([np.ptp(c[:, 0]) / 2 * h / w, np.ptp(c[:, 1]) / 2]).max()  # in v units
    cam.s = fill / half
    mid = 0.5 * (c.min(0) + c.max(0))
    cam.tx, cam.ty = -cam.s * mid[0], -cam.s * mid[1]
    if rng is not None and jitter > 0:
        cam.s *= 1 + rng.uniform(-jitter, jitter)
        cam.tx += rng.uniform(-jitter, jitter)
        cam.ty += rng.uniform(-jitter, jitter)
    return cam


@dataclasses.dataclass
class Raster:
    """Per pixel (H, W): face id (-1 background), depth (inf background), barycentric weights (H, W, 3)."""

    face: np.ndarray
    depth: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.face >= 0


def rasterise(pixels: np.ndarray, depth: np.ndarray, faces: np.ndarray, size) -> Raster:
    """Z-buffer the triangles faces (F, 3) of vertices at pixel coordinates (V, 2) with depth (V,):
    a pixel belongs to the nearest triangle that covers its centre (either winding). Vectorised over
    (triangle, pixel of its bounding box) pairs."""
    h, w = size
    tri = pixels[faces]  # (F, 3, 2)
    lo = np.floor(tri.min(1) - 0.5).astype(np.int64) + 1  # first pixel whose centre may be inside
    hi = np.floor(tri.max(1) - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [w - 1, h - 1])
    nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
    count = np.where((nx > 0) & (ny > 0), nx * ny, 0)
    face = np.repeat(np.arange(len(faces)), count)
    k = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    px = lo[face, 0] + k % nx[face]
    py = lo[face, 1] + k // nx[face]
    cx, cy = px + 0.5, py + 0.5
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    w0 = (b[:, 0] - cx) * (c[:, 1] - cy) - (b[:, 1] - cy) * (c[:, 0] - cx)
    w1 = (c[:, 0] - cx) * (a[:, 1] - cy) - (c[:, 1] - cy) * (a[:, 0] - cx)
    with np.errstate(divide="ignore", invalid="ignore"):
        bary = np.stack([w0, w1, area - w0 - w1], 1) / area[:, None]
    inside = (np.abs(area) > 1e-12) & (bary >= -1e-9).all(1)
    face, px, py, bary = face[inside], px[inside], py[inside], bary[inside]
    z = (bary * depth[faces[face]]).sum(1)
    pix = py * w + px
    order = np.lexsort((z, pix))
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]] if len(order) else order
    out_face = np.full(h * w, -1, np.int64)
    out_depth = np.full(h * w, np.inf)
    out_bary = np.zeros((h * w, 3))
    out_face[pix[first]], out_depth[pix[first]], out_bary[pix[first]] = face[first], z[first], bary[first]
    return Raster(out_face.reshape(h, w), out_depth.reshape(h, w), out_bary.reshape(h, w, 3))


@dataclasses.dataclass
class Render:
    """mask (H, W) bool; image (H, W, 3) float32 in [0, 1] (shaded body on a background);
    normals (H, W, 3) float32 camera-space unit normals (0 on the background); camera; raster."""

    mask: np.ndarray
    image: np.ndarray
    normals: np.ndarray
    camera: Camera
    raster: Raster


def render(vertices: np.ndarray, faces: np.ndarray, camera: Camera, rng: np.random.Generator | None = None) -> Render:
    """Render a mesh (V, 3), (F, 3) through ``camera``: a Lambertian body (random skin tone and
    light direction when ``rng`` is given) on a random grey background."""
    from meshreg.geometry import vertex_normals

    rng = rng or np.random.default_rng(0)
    pix, depth = camera.project(vertices)
    ras = rasterise(pix, depth, faces, camera.size)
    h, w = camera.size
    n_cam = camera.to_camera(vertex_normals(vertices, faces) + camera.centre)  # directions: turned and swapped
    m = ras.mask
    normals = np.zeros((h, w, 3))
    nn = (ras.bary[m][:, :, None] * n_cam[faces[ras.face[m]]]).sum(1)
    normals[m] = nn / np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
    light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(0.0, 0.8), -1.0])  # toward the light: camera side, above
    light /= np.linalg.norm(light)
    albedo = np.array([0.85, 0.64, 0.52]) * rng.uniform(0.45, 1.05) + rng.uniform(-0.05, 0.05, 3)
    shade = 0.25 + 0.75 * np.clip(normals[m] @ light, 0, 1)
    image = np.empty((h, w, 3))
    image[:] = rng.uniform(0.1, 0.9) + rng.normal(0, 0.02, (h, w, 1))
    image[m] = np.clip(albedo[None] * shade[:, None], 0, 1)
    return Render(m, np.clip(image, 0, 1).astype(np.float32), normals.astype(np.float32), camera, ras)


def augment_mask(mask: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """A copy of a (H, W) bool mask with segmentation-like errors, scaled by ``strength`` (0: none):
    erosion or dilation of the outline, holes, and a missing part (a disc cut where the body is)."""
    from scipy import ndimage

    out = mask.copy()
    if strength <= 0 or not mask.any():
        return out
    h, w = mask.shape
    px = max(h, w) / 128.0  # error sizes scale with the image
    r = int(round(rng.uniform(0, 2.5 * strength) * px))
    if r > 0:
        st = ndimage.generate_binary_structure(2, 1)
        out = ndimage.binary_dilation(out, st, r) if rng.random() < 0.5 else ndimage.binary_erosion(out, st, r)
    yy, xx = np.mgrid[:h, :w]
    ys, xs = np.nonzero(mask)
    for _ in range(rng.poisson(2 * strength)):  # holes
        i = rng.integers(len(ys))
        out &= (yy - ys[i]) ** 2 + (xx - xs[i]) ** 2 > (rng.uniform(1, 3) * px * strength) ** 2
    if rng.random() < 0.5 * strength:  # a missing part
        i = rng.integers(len(ys))
        out &= (yy - ys[i]) ** 2 + (xx - xs[i]) ** 2 > (rng.uniform(4, 10) * px * strength) ** 2
    return out
