"""Learned garment-to-body registration with graph convolutions, trained without ground truth (issue 4).

Two models, as in the thesis (``../shared/seeds/000_*``), each a GCN (meshreg.gcn) over the
garment's own mesh graph, so one model serves every garment topology:

* the **stretch** model smooths the garment (folds out, shape kept): x (G, 3) -> s = x + D_s;
  losses: normal consistency, vertex regulariser, edge preservation, collision with the body;
* the **register** model shrink-wraps the (stretched) garment onto the body: s -> w = s + D_r,
  pulled tight (mean squared edge length) but not into the body (collision), moving along the
  garment's normal (tangential motion penalised) and smoothly over the graph (registration-vector
  smoothness). Each vertex then takes the body point nearest w. A zero last layer (our warm start)
  is the identity, so the untrained model *is* closest-point transfer; the thesis pre-trained an
  autoencoder to the same end (``warm_start="autoencoder"``: random init, then 200 steps toward
  the identity).

Why a wrap: a garment made by pushing the body out along its normal is inverted exactly by the
closest point, so the thesis' losses (on the body, edge lengths kept) have nothing to add there and
measured worse (BENCHMARKS.md); the wrap bridges concave places (between the legs, under the arms)
as a tight cloth would, and its nearest body points are measured closer to the truth.

The body is an input (the thesis' future-work point): each vertex sees its closest-point
displacement, distance and the body normal there, beside its own normal. No loss sees the
ground truth; the validation error printed during training is for the record only.
"""
from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import numpy as np
import torch

from meshreg import gcn, losses

SCALE = 0.05  # metres: displacement features and outputs are in these units
TRAIN_SEED0, VAL_SEED0 = 1000, 5000  # garment seeds for training / validation (the bench uses 9000+)


@dataclasses.dataclass
class GcnTrainConfig:
    out: str = "runs/garment_gcn"
    garments_per_type: int = 16
    val_per_type: int = 3
    stretch_steps: int = 400
    steps: int = 10000
    hidden: int = 64
    layers: int = 5
    residual: bool = False
    lr: float = 2e-3
    w_tension: float = 3.0  # register: mean squared edge length (pulls the cloth tight)
    w_collision: float = 100.0  # register: penetration below a 2 mm margin
    w_tangent: float = 3.0  # register: motion along the surface
    w_smooth: float = 3.0  # register: registration-vector smoothness
    stretch: bool = False  # the thesis' first stage; measured to raise the error (BENCHMARKS.md)
    warm_start: str = "zero"  # or "autoencoder"
    seed: int = 0
    threads: int = 0

    @classmethod
    def from_file(cls, path) -> "GcnTrainConfig":
        from meshreg.io_utils import load_config

        return load_config(cls, path)


class Sample:
    """One garment on its body, with what every step needs: x (G, 3), faces, edges (E, 2), face
    pairs, adjacency, the mean squared edge length s2, the body as a trimesh, its vertices and
    vertex normals, and the sign that turns the garment's vertex normals outward."""

    def __init__(self, vertices, faces, body_vertices, body_faces, gt=None, kind: str = ""):
        import trimesh

        from meshreg import geometry

        self.kind, self.gt = kind, gt
        self.x = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)
        self.faces = torch.as_tensor(np.asarray(faces), dtype=torch.int64)
        self.edges = losses.mesh_edges(self.faces)
        self.pairs = losses.face_pairs(self.faces)
        self.adj = gcn.normalised_adjacency(self.edges, len(self.x))
        self.s2 = float((losses.edge_lengths(self.x, self.edges) ** 2).mean())
        self.body = trimesh.Trimesh(body_vertices, body_faces, process=False)
        self.body_points = torch.as_tensor(body_vertices, dtype=torch.float32)
        self.body_normals = torch.as_tensor(geometry.vertex_normals(body_vertices, body_faces), dtype=torch.float32)
        self.closest_x = self.closest(self.x)  # kept: the register features of an unstretched garment
        outward = ((self.x - self.closest_x[0]) * losses.vertex_normals(self.x, self.faces)).sum(1).mean()
        self.sign = 1.0 if float(outward) >= 0 else -1.0  # garments come with either winding
        self.features = None  # register-model input, set once the stretch is fixed

    def closest(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(G, 3) nearest body surface points of points (G, 3) and (G, 3) the body normals there."""
        import trimesh

        cp, _, tri = trimesh.proximity.closest_point(self.body, points.detach().double().numpy())
        n = self.body.face_normals[tri]
        return torch.as_tensor(cp, dtype=torch.float32), torch.as_tensor(n, dtype=torch.float32)

    def normals(self, points: torch.Tensor) -> torch.Tensor:
        """(G, 3) outward unit vertex normals of the garment at positions (G, 3)."""
        return self.sign * losses.vertex_normals(points, self.faces)


def _stretch_features(sample: Sample) -> torch.Tensor:
    """(G, 6): position about the garment centre (in 10 SCALE) and the outward vertex normal."""
    x = sample.x
    return torch.cat([(x - x.mean(0)) / (10 * SCALE), sample.normals(x)], 1)


def _register_features(s: torch.Tensor, sample: Sample) -> torch.Tensor:
    """(G, 11): closest-point displacement d (SCALE units), its length, its component along the
    garment normal, the body normal there, the garment's outward vertex normal."""
    cp, bn = sample.closest_x if s is sample.x else sample.closest(s)
    d, n = cp - s, sample.normals(s)
    return torch.cat([d / SCALE, d.norm(dim=1, keepdim=True) / SCALE, (d * n).sum(1, keepdim=True) / SCALE, bn, n], 1).detach()


def _net(c_in: int, cfg: GcnTrainConfig) -> gcn.GCN:
    net = gcn.GCN(c_in, 3, cfg.hidden, cfg.layers, residual=cfg.residual)
    torch.nn.init.zeros_(net.fc.weight)
    torch.nn.init.zeros_(net.fc.bias)
    return net


class GarmentGCN(torch.nn.Module):
    """The stretch and register models together. ``forward(sample)`` -> (s, w): the stretched
    garment (G, 3) and its wrap onto the body (G, 3), whose nearest body points are the registration."""

    def __init__(self, cfg: GcnTrainConfig):
        super().__init__()
        self.cfg = cfg
        self.stretch = _net(6, cfg) if cfg.stretch else None
        self.register = _net(11, cfg)

    def stretched(self, sample: Sample) -> torch.Tensor:
        if self.stretch is None:
            return sample.x
        return sample.x + 0.2 * SCALE * self.stretch(_stretch_features(sample), sample.adj)

    def forward(self, sample: Sample, s: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if s is None:
            s = self.stretched(sample)
        feats = sample.features if sample.features is not None else _register_features(s, sample)
        return s, s + SCALE * self.register(feats, sample.adj)


def stretch_loss(s: torch.Tensor, sample: Sample) -> tuple[torch.Tensor, dict]:
    """The thesis' stretch losses, scale-free: normal consistency, vertex and edge regularisers
    (in mean squared edge lengths), collision (penetration below a 5 mm margin)."""
    terms = {"normal": losses.normal_consistency(s, sample.faces, sample.pairs),
             "vertex": losses.vertex_regulariser(s, sample.x) / sample.s2,
             "edge": losses.edge_preservation(s, sample.x, sample.edges) / sample.s2,
             "collision": losses.collision(s, sample.body_points, sample.body_normals, 0.005) / sample.s2}
    total = 10 * terms["normal"] + 0.3 * terms["vertex"] + 2 * terms["edge"] + 10 * terms["collision"]
    return total, terms


def register_loss(w: torch.Tensor, s: torch.Tensor, sample: Sample, cfg: GcnTrainConfig) -> tuple[torch.Tensor, dict]:
    """The wrap's losses, in mean squared edge lengths of the garment: tension (mean squared edge
    length of w), collision (penetration of w below a 2 mm margin), tangential motion u - (u.n)n of
    u = w - s, smoothness of u over the graph."""
    u, n = w - s, sample.normals(s).detach()
    terms = {"tension": (losses.edge_lengths(w, sample.edges) ** 2).mean() / sample.s2,
             "collision": losses.collision(w, sample.body_points, sample.body_normals, 0.002) / sample.s2,
             "tangent": ((u - (u * n).sum(1, keepdim=True) * n) ** 2).sum(1).mean() / sample.s2,
             "smooth": losses.graph_smoothness(u, sample.edges) / sample.s2}
    total = (cfg.w_tension * terms["tension"] + cfg.w_collision * terms["collision"] + cfg.w_tangent * terms["tangent"]
             + cfg.w_smooth * terms["smooth"])
    return total, terms


def make_samples(per_type: int, seed0: int, progress: bool = False) -> list[Sample]:
    from meshreg.garments import TYPES, make_garment

    out = []
    for kind in TYPES:
        for k in range(per_type):
            g = make_garment(kind, seed0 + 100 * TYPES.index(kind) + k)
            out.append(Sample(g.vertices, g.faces, g.body_vertices, g.body_faces, g.gt, kind))
        if progress:
            print(f"  {per_type} {kind} garments", flush=True)
    return out


@torch.no_grad()
def predict(model: GarmentGCN, sample: Sample, snap: bool = True) -> np.ndarray:
    """(G, 3) registered body points: the nearest body surface points of the model's wrap w
    (``snap=False``: w itself)."""
    model.eval()
    _, w = model(sample)
    return sample.closest(w)[0].double().numpy() if snap else w.double().numpy()


def validation_error_mm(model: GarmentGCN, samples: list[Sample]) -> dict:
    """Mean correspondence error (mm) per garment type (uses the ground truth: for reporting only)."""
    per = {}
    for smp in samples:
        per.setdefault(smp.kind, []).append(float(np.linalg.norm(predict(model, smp) - smp.gt, axis=1).mean() * 1000))
    return {k: float(np.mean(v)) for k, v in per.items()}


def train(cfg: GcnTrainConfig, progress: bool = True) -> tuple[GarmentGCN, dict]:
    """Train both models on synthetic garments (seeds 1000+); returns the model and a log."""
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    if progress:
        print("making garments ...", flush=True)
    data = make_samples(cfg.garments_per_type, TRAIN_SEED0, progress)
    val = make_samples(cfg.val_per_type, VAL_SEED0) if cfg.val_per_type else []
    model = GarmentGCN(cfg)
    log = {"config": dataclasses.asdict(cfg), "stretch": [], "register": [], "val": []}
    if model.stretch is not None:
        opt = torch.optim.Adam(model.stretch.parameters(), lr=cfg.lr)
        for step in tqdm(range(cfg.stretch_steps), desc="stretch", disable=not progress):
            smp = data[rng.integers(len(data))]
            loss, terms = stretch_loss(model.stretched(smp), smp)
            opt.zero_grad()
            loss.backward()
            opt.step()
            log["stretch"].append([step, loss.item(), {k: v.item() for k, v in terms.items()}])
        model.stretch.requires_grad_(False)
    with torch.no_grad():
        stretched = [model.stretched(smp) for smp in data]
    for smp, st in zip(data, stretched):
        smp.features = _register_features(st, smp)
    if cfg.warm_start == "autoencoder":  # the thesis: random weights, first taught to output the input
        torch.nn.init.normal_(model.register.fc.weight, std=0.05)
        opt = torch.optim.Adam(model.register.parameters(), lr=cfg.lr)
        for _ in range(200):
            i = rng.integers(len(data))
            _, w = model(data[i], stretched[i])
            loss = ((w - stretched[i]) ** 2).sum(1).mean() / data[i].s2
            opt.zero_grad()
            loss.backward()
            opt.step()
    opt = torch.optim.Adam(model.register.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps, eta_min=cfg.lr * 0.1)
    if val:
        log["val"].append([0, validation_error_mm(model, val)])
    bar = tqdm(range(cfg.steps), desc="register", disable=not progress)
    for step in bar:
        model.train()
        i = rng.integers(len(data))
        _, w = model(data[i], stretched[i])
        loss, terms = register_loss(w, stretched[i], data[i], cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        log["register"].append([step, loss.item(), {k: v.item() for k, v in terms.items()}])
        if val and (step + 1) % max(1, cfg.steps // 5) == 0:
            log["val"].append([step + 1, validation_error_mm(model, val)])
            bar.set_postfix({k: round(v, 1) for k, v in log["val"][-1][1].items()})
    log["seconds"] = time.perf_counter() - t0
    return model.eval(), log


def reference_sample() -> Sample:
    """A fixed small case for checking weights: a sphere of radius 0.13 (642 vertices) around a
    'body' sphere of radius 0.10, metres."""
    import trimesh

    body = trimesh.creation.icosphere(subdivisions=2, radius=0.10)
    cloth = trimesh.creation.icosphere(subdivisions=3, radius=0.13)
    return Sample(cloth.vertices * [1.0, 1.0, 1.3], cloth.faces, body.vertices, body.faces)


@torch.no_grad()
def reference_prediction(model: GarmentGCN, n: int = 8) -> np.ndarray:
    """(n, 3) the wrap w of the first n vertices of reference_sample(), for the model card."""
    model.eval()
    return model(reference_sample())[1][:n].double().numpy()


def save_model(model: GarmentGCN, path, log: dict, extra: dict | None = None) -> dict:
    from meshreg.weights import save_weights

    tensors = {k: v.detach().clone() for k, v in model.state_dict().items()}
    card = {"name": "garment_gcn", "config": dataclasses.asdict(model.cfg), "train_seconds": round(log.get("seconds", 0.0), 1),
            "validation_mm": log["val"][-1][1] if log.get("val") else None,
            "check": {"what": "reference_prediction(model)", "values": reference_prediction(model).round(6).tolist()}, **(extra or {})}
    return save_weights(path, tensors, card)


@functools.lru_cache(maxsize=2)
def load_model(path=None) -> GarmentGCN:
    """The shipped model (meshreg/models/garment_gcn.safetensors) or one at ``path``."""
    from meshreg.weights import load_weights

    path = Path(path) if path else Path(__file__).parent / "models" / "garment_gcn.safetensors"
    tensors, card = load_weights(path)
    model = GarmentGCN(GcnTrainConfig(**card["config"]))
    model.load_state_dict(tensors)
    return model.eval()


def plot_log(log: dict, path) -> None:
    """Training curves (register loss terms, smoothed) as a PNG."""
    from meshreg.render import line_plot

    steps = np.array([r[0] for r in log["register"]])
    k = max(1, len(steps) // 50)
    curves = {}
    for name in ("tension", "collision", "tangent", "smooth"):
        v = np.array([r[2][name] for r in log["register"]])
        curves[name] = (steps[: len(v) // k * k].reshape(-1, k).mean(1), v[: len(v) // k * k].reshape(-1, k).mean(1))
    line_plot(path, curves, "step", "register loss terms (mean squared edge lengths)")
