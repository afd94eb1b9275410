"""Neural signed distance fields from points (issue 5, first part): coordinate MLPs with Gaussian
random Fourier features or SIREN, fitted with a surface term, normal alignment (when normals are
known) and the eikonal term, and a mesh extracted by marching cubes in the input's frame.

Measured (benchmarks/sdf_eval.py): SIREN with normals recovers an ellipsoid's semi-axes from 2,000
points within 0.2% in ~5 s; the Fourier-feature MLP (softplus) and fits without normals leave
spurious zero sets and are not yet usable (see BENCHMARKS.md).

Points are normalised into [-1, 1]^3 (centre and largest half-extent, with a 10% margin) before
fitting; the extracted mesh is mapped back, so it comes out in the input's units and frame.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from meshreg.errors import MeshregError

ENCODINGS = ("fourier", "siren")


class FourierMLP(torch.nn.Module):
    """x (B, 3) -> f (B, 1): [sin(2 pi B x), cos(2 pi B x)] with B ~ N(0, sigma^2) (features, 3), then an MLP."""

    def __init__(self, features: int = 64, sigma: float = 2.0, hidden: int = 96, layers: int = 3, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("b", torch.randn(features, 3, generator=g) * sigma)
        dims = [2 * features + 3] + [hidden] * layers
        self.net = torch.nn.Sequential(*[m for a, b in zip(dims[:-1], dims[1:]) for m in (torch.nn.Linear(a, b), torch.nn.Softplus(beta=100))],
                                       torch.nn.Linear(hidden, 1))

    def forward(self, x):
        proj = 2 * np.pi * x @ self.b.T
        return self.net(torch.cat([x, torch.sin(proj), torch.cos(proj)], dim=-1))


class Siren(torch.nn.Module):
    """x (B, 3) -> f (B, 1): sine layers sin(w0 (W x + b)) with SIREN's initialisation (Sitzmann et al. 2020)."""

    def __init__(self, hidden: int = 96, layers: int = 3, w0: float = 30.0, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        dims = [3] + [hidden] * layers
        self.layers = torch.nn.ModuleList(torch.nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.out = torch.nn.Linear(hidden, 1)
        self.w0 = w0
        with torch.no_grad():
            for i, lin in enumerate(self.layers):
                bound = 1.0 / 3 if i == 0 else np.sqrt(6 / lin.in_features) / w0
                lin.weight.uniform_(-bound, bound)
            bound = np.sqrt(6 / hidden) / w0
            self.out.weight.uniform_(-bound, bound)

    def forward(self, x):
        for lin in self.layers:
            x = torch.sin(self.w0 * lin(x))
        return self.out(x)


def make_field(encoding: str = "fourier", **kw) -> torch.nn.Module:
    if encoding not in ENCODINGS:
        raise MeshregError(f"unknown encoding '{encoding}'; choose one of {', '.join(ENCODINGS)}")
    return FourierMLP(**kw) if encoding == "fourier" else Siren(**kw)


@dataclasses.dataclass
class SdfOptions:
    """steps of Adam at lr; batch surface points per step (and as many free points); weights of the
    normal, eikonal and off-surface terms; curvature: optional weight on the Laplacian of f near the
    surface (the seed's curvature term); sign_weight: with normals, free points near the data are
    pulled toward the first-order signed distance (x - p) . n of their nearest point p, which
    removes the spurious interior zero sets plain SIREN fits leave. orient: points without normals get
    estimated, consistently oriented ones (Hoppe et al. 1992); False keeps the pure eikonal fit of
    unoriented points, which leaves spurious zero sets (BENCHMARKS.md)."""

    encoding: str = "siren"
    steps: int = 800
    lr: float = 1e-3
    batch: int = 1024
    normal_weight: float = 0.5
    eikonal_weight: float = 0.1
    off_surface_weight: float = 0.05
    curvature: float = 0.0
    sign_weight: float = 1.0  # free points within 0.15 of the data: pull f toward (x - p) . n (normals known)
    orient: bool = True  # without normals: estimate and orient them (local PCA + MST, Hoppe 1992) first
    sigma: float = 2.0
    seed: int = 0


@dataclasses.dataclass
class FittedSdf:
    model: torch.nn.Module
    centre: np.ndarray  # (3,)
    scale: float  # input units per normalised unit
    history: list

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) input-frame points -> (P,) signed distances in input units (approximate)."""
        x = torch.as_tensor((np.asarray(points, np.float64) - self.centre) / self.scale, dtype=torch.float32)
        with torch.no_grad():
            return np.concatenate([self.model(c).numpy()[:, 0] for c in torch.split(x, 65536)]) * self.scale


def adam_step(optim, sched, loss, step: int, steps: int, every: int, history: list, t0: float, bar=None, record=None) -> None:
    """One optimiser + scheduler step on ``loss``; every ``every`` steps (and the last) ``record``
    (default: the loss) and the elapsed seconds go to ``history``; ``bar`` (tqdm) advances."""
    optim.zero_grad()
    loss.backward()
    optim.step()
    sched.step()
    if step % every == 0 or step == steps - 1:
        history.append({"step": step, "loss": float((loss if record is None else record).detach()),
                        "seconds": round(time.perf_counter() - t0, 2)})
    if bar:
        bar.update(1)


def _grad(f, x):
    return torch.autograd.grad(f, x, torch.ones_like(f), create_graph=True)[0]


def fit_sdf(points: np.ndarray, normals: np.ndarray | None = None, opts: SdfOptions | None = None, progress: bool = False) -> FittedSdf:
    """Fit a field to surface points (N, 3) (and unit normals (N, 3), optional) in any units."""
    opts = opts or SdfOptions()
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10 or not np.isfinite(pts).all():
        raise MeshregError("need at least 10 finite 3D points")
    centre = (pts.min(0) + pts.max(0)) / 2
    scale = float(np.ptp(pts, axis=0).max() / 2 * 1.1)
    if scale <= 0:
        raise MeshregError("the points are all identical")
    torch.manual_seed(opts.seed)
    rng = np.random.default_rng(opts.seed)
    if normals is None and opts.orient:
        from meshreg.geometry import estimate_normals

        normals = estimate_normals(pts)
    x_all = torch.as_tensor((pts - centre) / scale, dtype=torch.float32)
    n_all = None if normals is None else torch.as_tensor(np.asarray(normals, np.float64), dtype=torch.float32)
    kw = {"sigma": opts.sigma, "seed": opts.seed} if opts.encoding == "fourier" else {"seed": opts.seed}
    model = make_field(opts.encoding, **kw)
    tree = None
    if n_all is not None:  # free points near the surface get a signed-distance estimate from the nearest normal
        from scipy.spatial import cKDTree

        tree = cKDTree(x_all.numpy())
    optim = torch.optim.Adam(model.parameters(), lr=opts.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, opts.steps, eta_min=opts.lr * 0.05)
    history = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=opts.steps, desc="sdf", unit="step", leave=False)
    t0 = time.perf_counter()
    for step in range(opts.steps):
        idx = torch.as_tensor(rng.integers(0, len(x_all), min(opts.batch, len(x_all))))
        xs = x_all[idx].clone().requires_grad_(True)
        xf = (torch.rand(len(idx), 3) * 2 - 1).requires_grad_(True)  # free points in the box
        fs, ff = model(xs), model(xf)
        gs, gf = _grad(fs, xs), _grad(ff, xf)
        loss = fs.abs().mean()
        if n_all is not None:
            loss = loss + opts.normal_weight * (1 - torch.nn.functional.cosine_similarity(gs, n_all[idx], dim=-1)).mean()
        loss = loss + opts.eikonal_weight * ((torch.cat([gs, gf]).norm(dim=-1) - 1) ** 2).mean()
        loss = loss + opts.off_surface_weight * torch.exp(-100 * ff.abs()).mean()
        if tree is not None:
            d, j = tree.query(xf.detach().numpy())
            j = torch.as_tensor(j)
            est = ((xf.detach() - x_all[j]) * n_all[j]).sum(-1)  # (x - p) . n: signed, first order
            near = torch.as_tensor(d < 0.15)
            if near.any():
                loss = loss + opts.sign_weight * (ff[near, 0] - est[near]).abs().mean()
        if opts.curvature > 0:  # the Laplacian of f at the surface points (second derivatives)
            lap = sum(torch.autograd.grad(gs[:, k].sum(), xs, create_graph=True)[0][:, k] for k in range(3))
            loss = loss + opts.curvature * lap.abs().mean()
        adam_step(optim, sched, loss, step, opts.steps, 100, history, t0, bar)
    if bar:
        bar.close()
    return FittedSdf(model.eval(), centre, scale, history)


def extract_mesh(field: FittedSdf, resolution: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the zero level on a resolution^3 grid over the fitted box:
    vertices (V, 3) in the input's frame, faces (F, 3) outward."""
    from skimage.measure import marching_cubes

    if not 8 <= resolution <= 512:
        raise MeshregError(f"--resolution must be in [8, 512]; got {resolution}")
    g = np.linspace(-1, 1, resolution)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    vals = field(grid * field.scale + field.centre).reshape((resolution,) * 3)
    if not (vals.min() < 0 < vals.max()):
        raise MeshregError("the fitted field has no surface inside its box")
    v, f, _, _ = marching_cubes(vals, level=0.0, spacing=(2 / (resolution - 1),) * 3)
    v, f = _largest_piece(v, f.astype(np.int64))  # spurious zero sets far from the data are dropped
    return (v - 1) * field.scale + field.centre, f


def _largest_piece(v, f):
    import trimesh

    parts = trimesh.Trimesh(v, f, process=False).split(only_watertight=False)
    if len(parts) <= 1:
        return v, f
    big = max(parts, key=lambda m: len(m.faces))
    return np.asarray(big.vertices), np.asarray(big.faces, np.int64)


def semi_axes(vertices: np.ndarray) -> np.ndarray:
    """(3,) half-extents of a mesh along its principal axes, largest first."""
    c = vertices - vertices.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    proj = c @ vt.T
    return np.sort((proj.max(0) - proj.min(0)) / 2)[::-1]


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean closest-point distance between point sets (P, 3) and (Q, 3)."""
    from scipy.spatial import cKDTree

    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2)
