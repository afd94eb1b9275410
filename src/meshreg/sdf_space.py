"""Shape spaces of signed distance fields (issue 5): a DeepSDF-style auto-decoder and a PointNet
encoder alternative, over one of the seed's shape families.

A latent-conditioned field f(z, x) (the decoder) is shared by all shapes. With the auto-decoder each
training shape owns a code z_i (initialised from N(0, 0.01^2), with a Gaussian prior
||z||^2 / sigma^2), learned jointly with the decoder; a new shape's code is found by test-time
optimisation of z alone. With the PointNet encoder, z = E(points) and E is trained with the decoder.
The loss is DeepSDF's clamped L1 on signed-distance samples. Shapes are normalised by one shared
scale (the family's largest extent), never per shape, so sizes stay meaningful.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from meshreg.errors import MeshregError
from meshreg.sdf import adam_step

ENCODERS = ("autodecoder", "pointnet")


class LatentField(torch.nn.Module):
    """(z (B, L), x (B, D)) -> f (B,): an MLP over [z, x, sin(2 pi B x), cos(2 pi B x)] with a skip
    connection of the input into the middle layer and ReLU activations, as DeepSDF's (softplus is
    6x slower on the CPU)."""

    def __init__(self, dim: int = 3, latent: int = 32, hidden: int = 256, layers: int = 4, features: int = 32,
                 sigma: float = 1.0, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("b", torch.randn(features, dim, generator=g) * sigma)
        n_in = latent + dim + 2 * features
        self.mid = layers // 2
        dims_in = [n_in] + [hidden] * (layers - 1)
        dims_in[self.mid] = hidden + n_in
        self.layers = torch.nn.ModuleList(torch.nn.Linear(a, hidden) for a in dims_in)
        self.out = torch.nn.Linear(hidden, 1)
        self.act = torch.nn.ReLU()

    def forward(self, z, x):
        proj = 2 * np.pi * x @ self.b.T
        inp = torch.cat([z, x, torch.sin(proj), torch.cos(proj)], dim=-1)
        h = inp
        for i, lin in enumerate(self.layers):
            if i == self.mid:
                h = torch.cat([h, inp], dim=-1)
            h = self.act(lin(h))
        return self.out(h)[..., 0]


class PointNetEncoder(torch.nn.Module):
    """points (S, N, D) -> z (S, L): a shared per-point MLP D-64-128-256, max pooling, then 256-128-L."""

    def __init__(self, dim: int = 3, latent: int = 32):
        super().__init__()
        self.point = torch.nn.Sequential(torch.nn.Linear(dim, 64), torch.nn.ReLU(), torch.nn.Linear(64, 128), torch.nn.ReLU(),
                                         torch.nn.Linear(128, 256))
        self.head = torch.nn.Sequential(torch.nn.ReLU(), torch.nn.Linear(256, 128), torch.nn.ReLU(), torch.nn.Linear(128, latent))

    def forward(self, points):
        return self.head(self.point(points).max(dim=-2).values)


@dataclasses.dataclass
class SpaceOptions:
    """encoder: autodecoder | pointnet; steps of Adam, each on shapes_per_step shapes x
    points_per_step samples; clamp: DeepSDF's delta (normalised units); code_sigma: the prior's
    standard deviation on each latent coordinate."""

    encoder: str = "autodecoder"
    latent: int = 32
    hidden: int = 256
    layers: int = 4
    steps: int = 1500
    shapes_per_step: int = 16
    points_per_step: int = 1024
    lr: float = 5e-4
    code_lr: float = 2e-3
    clamp: float = 0.1
    code_sigma: float = 0.1
    encoder_points: int = 1024
    seed: int = 0
    max_seconds: float | None = None


@dataclasses.dataclass
class ShapeSpace:
    """A trained space. decoder: f(z, x) in normalised units; codes: (S, L) training codes;
    scale: data units per normalised unit; encoder: PointNet (or None for the auto-decoder)."""

    decoder: LatentField
    codes: torch.Tensor
    scale: float
    dim: int
    options: SpaceOptions
    family: str = ""
    encoder: PointNetEncoder | None = None
    history: list = dataclasses.field(default_factory=list)
    seconds: float = 0.0

    def sdf(self, z: torch.Tensor, x: np.ndarray) -> np.ndarray:
        """Signed distances (P,) in data units of shape code z (L,) at data-unit points x (P, D)."""
        xt = torch.as_tensor(np.asarray(x) / self.scale, dtype=torch.float32)
        with torch.no_grad():
            return np.concatenate([self.decoder(z.expand(len(c), -1), c).numpy() for c in torch.split(xt, 65536)]) * self.scale

    def encode(self, points: np.ndarray) -> torch.Tensor:
        """PointNet code (L,) of surface points (N, D) in data units."""
        if self.encoder is None:
            raise MeshregError("this shape space is an auto-decoder; use fit_code")
        with torch.no_grad():
            return self.encoder(torch.as_tensor(np.asarray(points) / self.scale, dtype=torch.float32)[None])[0]


def family_scale(surfaces: np.ndarray) -> float:
    """One normalisation for a family: its largest absolute coordinate, with a 10% margin."""
    return float(np.abs(surfaces).max() * 1.1)


def train_space(surfaces: np.ndarray, normals: np.ndarray, samples: np.ndarray, distances: np.ndarray,
                opts: SpaceOptions | None = None, family: str = "", progress: bool = False) -> ShapeSpace:
    """Train a shape space on S shapes.

    surfaces (S, N, D), normals (S, N, D): oriented surface points (the encoder's input);
    samples (S, M, D), distances (S, M): signed-distance samples; all in data units."""
    opts = opts or SpaceOptions()
    if opts.encoder not in ENCODERS:
        raise MeshregError(f"unknown encoder '{opts.encoder}'; choose one of {', '.join(ENCODERS)}")
    s, m, dim = samples.shape
    scale = family_scale(surfaces)
    torch.manual_seed(opts.seed)
    rng = np.random.default_rng(opts.seed)
    xs = torch.as_tensor(samples / scale, dtype=torch.float32)
    ds = torch.as_tensor(distances / scale, dtype=torch.float32)
    surf = torch.as_tensor(surfaces / scale, dtype=torch.float32)
    decoder = LatentField(dim, opts.latent, opts.hidden, opts.layers, seed=opts.seed)
    encoder = PointNetEncoder(dim, opts.latent) if opts.encoder == "pointnet" else None
    codes = torch.nn.Parameter(torch.randn(s, opts.latent) * 0.01)
    groups = [{"params": decoder.parameters(), "lr": opts.lr}]
    groups.append({"params": encoder.parameters(), "lr": opts.lr} if encoder else {"params": [codes], "lr": opts.code_lr})
    optim = torch.optim.Adam(groups)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, opts.steps, eta_min=opts.lr * 0.05)
    history, bar, t0 = [], None, time.perf_counter()
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=opts.steps, desc=f"shape space ({opts.encoder})", unit="step", leave=False)
    k = min(opts.shapes_per_step, s)
    for step in range(opts.steps):
        shp = torch.as_tensor(rng.choice(s, k, replace=False))
        pid = torch.as_tensor(rng.integers(0, m, (k, opts.points_per_step)))
        x = xs[shp[:, None], pid]  # (k, P, D)
        d = ds[shp[:, None], pid]
        if encoder is not None:
            eid = torch.as_tensor(rng.integers(0, surf.shape[1], (k, opts.encoder_points)))
            z = encoder(surf[shp[:, None], eid])
        else:
            z = codes[shp]
        f = decoder(z[:, None].expand(-1, x.shape[1], -1).reshape(-1, opts.latent), x.reshape(-1, dim))
        loss = (f.clamp(-opts.clamp, opts.clamp) - d.reshape(-1).clamp(-opts.clamp, opts.clamp)).abs().mean()
        prior = (z ** 2).sum(-1).mean() / opts.code_sigma ** 2 * 1e-4
        adam_step(optim, sched, loss + prior, step, opts.steps, 50, history, t0, bar, record=loss)  # history: the data term
        if opts.max_seconds and time.perf_counter() - t0 > opts.max_seconds:
            break
    if bar:
        bar.close()
    decoder.eval()
    with torch.no_grad():
        if encoder is not None:
            encoder.eval()
            final = torch.cat([encoder(surf[i:i + 1, :: max(1, surf.shape[1] // opts.encoder_points)]) for i in range(s)])
        else:
            final = codes.detach().clone()
    return ShapeSpace(decoder, final, scale, dim, opts, family, encoder, history, time.perf_counter() - t0)


def fit_code(space: ShapeSpace, samples: np.ndarray, distances: np.ndarray, steps: int = 300, lr: float = 5e-3,
             init: torch.Tensor | None = None, seed: int = 0, batch: int = 4096) -> torch.Tensor:
    """Test-time optimisation of a code (L,) to signed-distance samples (M, D), (M,) in data units,
    under the space's Gaussian prior, with the decoder fixed (DeepSDF's inference)."""
    opts = space.options
    torch.manual_seed(seed)
    x = torch.as_tensor(samples / space.scale, dtype=torch.float32)
    d = torch.as_tensor(distances / space.scale, dtype=torch.float32).clamp(-opts.clamp, opts.clamp)
    z = torch.nn.Parameter((torch.randn(opts.latent) * 0.01) if init is None else init.clone())
    optim = torch.optim.Adam([z], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optim, steps, eta_min=lr * 0.1)
    gen = torch.Generator().manual_seed(seed)
    for p in space.decoder.parameters():
        p.requires_grad_(False)
    try:
        for _ in range(steps):
            i = torch.randint(0, len(x), (min(batch, len(x)),), generator=gen)
            f = space.decoder(z.expand(len(i), -1), x[i]).clamp(-opts.clamp, opts.clamp)
            loss = (f - d[i]).abs().mean() + (z ** 2).sum() / opts.code_sigma ** 2 * 1e-4
            optim.zero_grad()
            loss.backward()
            optim.step()
            sched.step()
    finally:
        for p in space.decoder.parameters():
            p.requires_grad_(True)
    return z.detach()


def decode_mesh(space: ShapeSpace, z: torch.Tensor, resolution: int = 96):
    """The zero level of code z (L,): for D = 3 a mesh (V, 3), (F, 3); for D = 2 the longest contour
    (K, 2); in data units."""
    if not 8 <= resolution <= 512:
        raise MeshregError(f"--resolution must be in [8, 512]; got {resolution}")
    g = np.linspace(-1, 1, resolution)
    grid = np.stack(np.meshgrid(*([g] * space.dim), indexing="ij"), axis=-1).reshape(-1, space.dim)
    vals = space.sdf(z, grid * space.scale).reshape((resolution,) * space.dim)
    if not (vals.min() < 0 < vals.max()):
        raise MeshregError("this code's field has no surface inside the space's box")
    step = 2 / (resolution - 1)
    if space.dim == 2:
        from skimage.measure import find_contours

        c = max(find_contours(vals, 0.0), key=len)
        return (c * step - 1) * space.scale, None
    from skimage.measure import marching_cubes

    from meshreg.sdf import _largest_piece

    v, f, _, _ = marching_cubes(vals, level=0.0, spacing=(step,) * 3)
    v, f = _largest_piece(v, f.astype(np.int64))
    return (v - 1) * space.scale, f


def save_space(space: ShapeSpace, path, card: dict | None = None) -> dict:
    """Write the space as safetensors (decoder, codes, encoder) with a model card beside it."""
    from meshreg.weights import save_weights

    tensors = {f"decoder.{k}": v for k, v in space.decoder.state_dict().items()}
    tensors["codes"] = space.codes
    if space.encoder is not None:
        tensors.update({f"encoder.{k}": v for k, v in space.encoder.state_dict().items()})
    meta = {"kind": "meshreg.sdf_space", "family": space.family, "dim": space.dim, "scale": space.scale,
            "options": dataclasses.asdict(space.options), "train_seconds": round(space.seconds, 1),
            "final_loss": space.history[-1]["loss"] if space.history else None, **(card or {})}
    return save_weights(path, tensors, meta)


def load_space(path) -> ShapeSpace:
    """Read a space written by save_space (checksum-verified); raises MeshregError otherwise."""
    from meshreg.weights import load_weights

    tensors, card = load_weights(path)
    if card.get("kind") != "meshreg.sdf_space":
        raise MeshregError(f"{path}: not a meshreg shape space (its card's kind is {card.get('kind')!r})")
    try:
        opts = SpaceOptions(**card["options"])
        dim = int(card["dim"])
        decoder = LatentField(dim, opts.latent, opts.hidden, opts.layers)
        decoder.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("decoder.")})
        encoder = None
        if opts.encoder == "pointnet":
            encoder = PointNetEncoder(dim, opts.latent)
            encoder.load_state_dict({k[8:]: v for k, v in tensors.items() if k.startswith("encoder.")})
            encoder.eval()
    except (KeyError, TypeError, RuntimeError) as exc:
        raise MeshregError(f"{path}: the shape space does not match its card ({str(exc).splitlines()[0][:100]})") from None
    return ShapeSpace(decoder.eval(), tensors["codes"], float(card["scale"]), dim, opts, card.get("family", ""), encoder)


def interpolation_figure(space: ShapeSpace, path, pairs=((0, 1), (2, 3), (4, 5)), steps: int = 5, resolution: int = 64) -> None:
    """A PNG like the seed's averaged shapes: each row decodes (1 - t) z_i + t z_j for t in [0, 1],
    the training shapes i and j at the ends (grey) and the blends between them (blue)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from meshreg.geometry import face_normals
    from meshreg.render import save_figure

    pairs = [(i, j) for i, j in pairs if max(i, j) < len(space.codes)] or [(0, len(space.codes) - 1)]
    fig, axes = plt.subplots(len(pairs), steps, figsize=(1.9 * steps, 2.6 * len(pairs)), squeeze=False)
    for row, (i, j) in enumerate(pairs):
        for col, t in enumerate(np.linspace(0, 1, steps)):
            ax = axes[row, col]
            colour = (0.55, 0.55, 0.55) if col in (0, steps - 1) else (0.25, 0.45, 0.85)
            v, f = decode_mesh(space, (1 - t) * space.codes[i] + t * space.codes[j], resolution)
            if space.dim == 2:
                ax.fill(v[:, 0], v[:, 1], color=colour)
            else:  # front view (looking along +y), z up, painter's order
                order = np.argsort(-(v[f].mean(1)[:, 1]))
                shade = np.clip(np.abs(face_normals(v, f)[order, 1]) * 0.7 + 0.3, 0, 1)[:, None]
                ax.add_collection(PolyCollection(v[f][order][:, :, [0, 2]], facecolors=np.c_[shade * colour, np.ones(len(f))],
                                                 edgecolors="none", antialiased=False))
                ax.set_xlim(-space.scale, space.scale)
                ax.set_ylim(-space.scale, space.scale)
            ax.set_aspect("equal")
            ax.set_axis_off()
            ax.set_title(f"z{i}" if col == 0 else f"z{j}" if col == steps - 1 else f"t={t:.2f}", fontsize=8)
    fig.suptitle(f"{space.family} shape space ({space.options.encoder}): latent interpolation", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
