"""The LVD network: an IF-Net-style multi-scale 3D CNN over a clamped distance-field grid of the
normalised scan, and a per-vertex descent head.

Normalised frame: canonical metres (z up) minus the scan's bounding-box centre, divided by
``LvdConfig.extent``; the grid spans [-1, 1]^3. The head sees trilinear features of every level at
the query point, the query point itself and Fourier features of the vertex's rest position (its
identity), and predicts that vertex's step, of norm at most ``clip``.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.spatial import cKDTree


@dataclasses.dataclass
class LvdConfig:
    grid: int = 32  # grid resolution R (R^3 cells); 64 on a GPU
    bands: tuple = (0.02, 0.06, 0.2)  # distance channels: clamp(d, 0, b) / b, normalised units
    channels: tuple = (16, 32, 64, 96)  # CNN widths per level (each level halves the resolution)
    hidden: int = 256
    fourier: int = 6  # octaves of the rest-position encoding
    clip: float = 0.1  # largest step per iteration (normalised units, 12 cm)
    extent: float = 1.2  # metres per normalised unit (the grid spans 2.4 m)
    iters: int = 20
    tol: float = 0.002  # stop when the mean step is below this (normalised; 2.4 mm)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def normalise(points: np.ndarray, cfg: LvdConfig) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) canonical metres -> normalised points (N, 3) and the centre (3,) used."""
    centre = 0.5 * (points.min(0) + points.max(0))
    return (points - centre) / cfg.extent, centre


def distance_grid(points: np.ndarray, cfg: LvdConfig) -> np.ndarray:
    """(C, R, R, R) float32 clamped distances from the grid's cell centres to normalised points (N, 3).

    Axis order (z, y, x), as ``grid_sample`` reads a volume indexed [D, H, W] with xyz coordinates.
    """
    r = cfg.grid
    c = (np.arange(r) + 0.5) / r * 2 - 1
    zz, yy, xx = np.meshgrid(c, c, c, indexing="ij")
    q = np.stack([xx, yy, zz], -1).reshape(-1, 3)
    # beyond the widest band every channel is 1: the bound keeps far cells cheap
    d, _ = cKDTree(points).query(q, distance_upper_bound=max(cfg.bands), workers=-1)
    d = np.minimum(d, max(cfg.bands)).reshape(r, r, r)
    return np.stack([np.minimum(d, b) / b for b in cfg.bands]).astype(np.float32)


def rest_encoding(rest: torch.Tensor, octaves: int) -> torch.Tensor:
    """(V, 3) normalised rest positions -> (V, 3 + 6 * octaves) Fourier features."""
    freqs = (2.0 ** torch.arange(octaves, dtype=rest.dtype)) * np.pi
    ang = rest[:, :, None] * freqs  # (V, 3, K)
    return torch.cat([rest, torch.sin(ang).flatten(1), torch.cos(ang).flatten(1)], dim=1)


class Encoder(nn.Module):
    """Multi-scale 3D CNN. grid (B, C, R, R, R) -> [grid, level1 (R), level2 (R/2), ...]."""

    def __init__(self, cfg: LvdConfig):
        super().__init__()
        blocks, cin = [], len(cfg.bands)
        for k, cout in enumerate(cfg.channels):
            blocks.append(nn.Sequential(
                nn.Conv3d(cin, cout, 3, padding=1), nn.ReLU(inplace=True),
                nn.Conv3d(cout, cout, 3, padding=1), nn.ReLU(inplace=True),
            ))
            cin = cout
        self.blocks = nn.ModuleList(blocks)
        self.out_features = len(cfg.bands) + sum(cfg.channels)

    def forward(self, grid: torch.Tensor) -> list[torch.Tensor]:
        vols, x = [grid], grid
        for k, block in enumerate(self.blocks):
            if k > 0:
                x = F.max_pool3d(x, 2)
            x = block(x)
            vols.append(x)
        return vols


def sample_features(vols: list[torch.Tensor], q: torch.Tensor) -> torch.Tensor:
    """Trilinear features (B, Q, F) of every volume at normalised points q (B, Q, 3)."""
    g = q[:, :, None, None, :]  # (B, Q, 1, 1, 3) xyz in [-1, 1]
    feats = [F.grid_sample(v, g, mode="bilinear", padding_mode="border", align_corners=False)[:, :, :, 0, 0] for v in vols]
    return torch.cat(feats, dim=1).transpose(1, 2)


class DescentHead(nn.Module):
    """Per-vertex step: MLP([features (F), query xyz (3), rest encoding (E)]) -> (3,), norm <= clip."""

    def __init__(self, n_features: int, n_rest: int, cfg: LvdConfig):
        super().__init__()
        h = cfg.hidden
        self.clip = cfg.clip
        self.net = nn.Sequential(
            nn.Linear(n_features + 3 + n_rest, h), nn.ReLU(inplace=True),
            nn.Linear(h, h), nn.ReLU(inplace=True),
            nn.Linear(h, h), nn.ReLU(inplace=True),
            nn.Linear(h, 3),
        )

    def forward(self, feats, q, rest_enc):
        step = self.net(torch.cat([feats, q, rest_enc], dim=-1))
        norm = step.norm(dim=-1, keepdim=True)
        return step * torch.clamp(self.clip / (norm + 1e-9), max=1.0)  # a smooth-enough clip to the ball


class LVD(nn.Module):
    """Encoder + head for one template. rest: (V, 3) template rest vertices in metres."""

    def __init__(self, rest: np.ndarray, cfg: LvdConfig | None = None):
        super().__init__()
        self.cfg = cfg or LvdConfig()
        r = torch.as_tensor(rest, dtype=torch.float32)
        self.register_buffer("rest_centre", 0.5 * (r.min(0).values + r.max(0).values), persistent=False)
        self.register_buffer("rest_enc", self.encode_rest(r), persistent=False)
        self.encoder = Encoder(self.cfg)
        self.head = DescentHead(self.encoder.out_features, self.rest_enc.shape[1], self.cfg)

    def encode_rest(self, rest_points: torch.Tensor) -> torch.Tensor:
        """(P, 3) points on the template at rest, metres -> (P, E) identity encodings."""
        return rest_encoding((rest_points - self.rest_centre) / self.cfg.extent, self.cfg.fourier)

    def step(self, vols, q: torch.Tensor, vid: torch.Tensor) -> torch.Tensor:
        """Steps (B, Q, 3) for vertices vid (B, Q) at normalised positions q (B, Q, 3)."""
        return self.head(sample_features(vols, q), q, self.rest_enc[vid])

    @torch.no_grad()
    def descend(self, vols, enc: torch.Tensor, x0: torch.Tensor | None = None, iters: int | None = None, tol: float | None = None,
                trajectory: list | None = None):
        """Iterate x <- x + step(x) for P template points with encodings enc (P, E).

        vols: the encoder's output for one scan; x0: (P, 3) start (default: the grid centre).
        Returns positions (P, 3) normalised, the last step norms (P,), the mean step per iteration;
        ``trajectory``, if a list, receives the positions after every iteration.
        """
        iters = self.cfg.iters if iters is None else iters
        tol = self.cfg.tol if tol is None else tol
        x = torch.zeros(1, len(enc), 3) if x0 is None else x0[None].float()
        e = enc[None]
        history, s = [], torch.zeros_like(x)
        for _ in range(iters):
            s = self.head(sample_features(vols, x), x, e)
            x = x + s
            history.append(float(s.norm(dim=-1).mean()))
            if trajectory is not None:
                trajectory.append(x[0].clone())
            if history[-1] < tol:
                break
        return x[0], s[0].norm(dim=-1), history
