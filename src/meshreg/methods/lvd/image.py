"""Single-image LVD (issue 9): a stacked hourglass (group norm) over a foreground mask gives
pixel-aligned feature maps; each template vertex samples them at its projection under the
weak-perspective camera and, with its depth and identity, predicts its own step (the scan LVD's
per-vertex head, :class:`meshreg.methods.lvd.model.DescentHead`).

Normalised frame: the camera's (u, v) image coordinates in [-1, 1] (v up) and depth d = s * (depth -
the body's mean depth), so one unit is the same length on all three axes. A silhouette looks the
same from the front and from the back, so the model assumes the person roughly faces the camera
(``yaw_range``: within 75 degrees). A mask fixes a body up to
its metric scale; meshreg reports vertices in this frame times ``1 / s_nominal`` (a 1.7 m tall body in
the training framing), and the accuracy after a scale and translation alignment.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from meshreg.methods.lvd.model import DescentHead, rest_encoding


@dataclasses.dataclass
class ImageLvdConfig:
    res: int = 128  # input mask resolution (square)
    channels: int = 32  # hourglass width
    stacks: int = 1  # stacked hourglasses; 2+ on a GPU
    depth: int = 3  # down-samplings inside each hourglass
    hidden: int = 256
    fourier: int = 6
    clip: float = 0.1
    iters: int = 20
    tol: float = 0.002
    fill: float = 0.85  # framing of the training renders (half-height of the body in v units)
    yaw_range: float = 75.0  # degrees either side of facing the camera (a mask cannot tell front from back)
    shading: bool = False  # a second input channel: the image's shading inside the mask (depth cues)
    shading_dropout: float = 0.25  # training samples given no shading, so a bare mask still works

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class Residual(nn.Module):
    """GroupNorm-ReLU-conv residual block, (B, C, H, W) -> same."""

    def __init__(self, c: int):
        super().__init__()
        g = max(1, c // 8)
        self.body = nn.Sequential(nn.GroupNorm(g, c), nn.ReLU(inplace=True), nn.Conv2d(c, c, 3, padding=1),
                                  nn.GroupNorm(g, c), nn.ReLU(inplace=True), nn.Conv2d(c, c, 3, padding=1))

    def forward(self, x):
        return x + self.body(x)


class Hourglass(nn.Module):
    """Recursive hourglass of ``depth`` levels: (B, C, H, W) -> (B, C, H, W), H and W divisible by 2^depth."""

    def __init__(self, c: int, depth: int):
        super().__init__()
        self.skip, self.down = Residual(c), Residual(c)
        self.inner = Hourglass(c, depth - 1) if depth > 1 else Residual(c)
        self.up = Residual(c)

    def forward(self, x):
        y = self.up(self.inner(self.down(F.max_pool2d(x, 2))))
        return self.skip(x) + F.interpolate(y, scale_factor=2, mode="nearest")


class ImageEncoder(nn.Module):
    """input (B, C, R, R) (mask, and shading when ``cfg.shading``) -> [mask, stem (R/2), hourglass 1
    (R/2), ...] feature maps."""

    def __init__(self, cfg: ImageLvdConfig):
        super().__init__()
        c = cfg.channels
        self.stem = nn.Sequential(nn.Conv2d(2 if cfg.shading else 1, c, 7, stride=2, padding=3), Residual(c))
        self.stacks = nn.ModuleList(nn.Sequential(Hourglass(c, cfg.depth), Residual(c)) for _ in range(cfg.stacks))
        self.out_features = 1 + c * (1 + cfg.stacks)

    def forward(self, inputs: torch.Tensor) -> list[torch.Tensor]:
        maps, x = [inputs[:, :1]], self.stem(inputs)
        maps.append(x)
        for stack in self.stacks:
            x = x + stack(x)
            maps.append(x)
        return maps


def sample_pixel_features(maps: list[torch.Tensor], q: torch.Tensor) -> torch.Tensor:
    """Bilinear features (B, Q, F) of every map at the projections (u, v) of points q (B, Q, 3)."""
    g = torch.stack([q[..., 0], -q[..., 1]], -1)[:, :, None, :]  # grid_sample's y points down
    feats = [F.grid_sample(m, g, mode="bilinear", padding_mode="zeros", align_corners=False)[:, :, :, 0] for m in maps]
    return torch.cat(feats, 1).transpose(1, 2)


class ImageLVD(nn.Module):
    """Hourglass + per-vertex head for the Anny template. rest: (V, 3) rest vertices, metres."""

    def __init__(self, rest: np.ndarray, cfg: ImageLvdConfig | None = None):
        super().__init__()
        self.cfg = cfg or ImageLvdConfig()
        r = torch.as_tensor(rest, dtype=torch.float32)
        centre = 0.5 * (r.min(0).values + r.max(0).values)
        self.register_buffer("rest_enc", rest_encoding((r - centre) / 1.2, self.cfg.fourier), persistent=False)
        self.encoder = ImageEncoder(self.cfg)
        self.head = DescentHead(self.encoder.out_features, self.rest_enc.shape[1], self.cfg)

    def step(self, maps, q: torch.Tensor, vid: torch.Tensor) -> torch.Tensor:
        """Steps (B, Q, 3) for vertices vid (B, Q) at normalised positions q (B, Q, 3)."""
        return self.head(sample_pixel_features(maps, q), q, self.rest_enc[vid])

    @torch.no_grad()
    def descend(self, inputs: torch.Tensor, iters: int | None = None, tol: float | None = None):
        """All vertices from the image centre for one input (1, C, R, R) (:func:`network_input`):
        positions (V, 3), last step norms (V,), mean step per iteration."""
        if inputs.shape[1] < self.encoder.stem[0].in_channels:  # a bare mask into a shading model
            inputs = torch.cat([inputs, torch.zeros_like(inputs)], 1)
        maps = self.encoder(inputs)
        x = torch.zeros(1, len(self.rest_enc), 3)
        vid = torch.arange(len(self.rest_enc))[None]
        history, s = [], torch.zeros_like(x)
        for _ in range(self.cfg.iters if iters is None else iters):
            s = self.step(maps, x, vid)
            x = x + s
            history.append(float(s.norm(dim=-1).mean()))
            if history[-1] < (self.cfg.tol if tol is None else tol):
                break
        return x[0], s[0].norm(dim=-1), history


def shading_channel(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(R, R) float32 the image's luminance inside the mask, normalised to zero mean and unit
    spread there (so skin tone and light strength do not matter), clipped to +-3, 0 outside; all 0
    where the image has no shading (a bare mask)."""
    lum = image @ np.array([0.299, 0.587, 0.114]) if image.ndim == 3 else np.asarray(image, np.float64)
    m = mask.astype(bool)
    out = np.zeros(mask.shape, np.float32)
    if m.sum() < 10:
        return out
    g = lum[m]
    sd = g.std()
    if sd < 0.01:
        return out
    out[m] = np.clip((g - g.mean()) / sd, -3, 3)
    return out


def network_input(mask: np.ndarray, image: np.ndarray | None, cfg: ImageLvdConfig) -> np.ndarray:
    """(C, R, R) float32 network input from a framed mask (R, R) and the framed image (R, R, 3) or None."""
    chans = [mask.astype(np.float32)]
    if cfg.shading:
        chans.append(np.zeros_like(chans[0]) if image is None else shading_channel(image, mask))
    return np.stack(chans)


def normalised_truth(verts: np.ndarray, camera) -> np.ndarray:
    """(V, 3) posed vertices (metres, canonical) -> the normalised frame of ``camera``."""
    pix, depth = camera.project(verts)
    h, w = camera.size
    u, v = pix[:, 0] / w * 2 - 1, 1 - pix[:, 1] / h * 2
    return np.stack([u, v, camera.s * (depth - depth.mean())], 1)


def make_image_sample(verts: np.ndarray, faces: np.ndarray, cfg: ImageLvdConfig, rng: np.random.Generator, n_query: int = 2048):
    """One sample: input (C, R, R) (the mask augmented in half the samples; with ``cfg.shading``,
    the render's shading in all but ``shading_dropout`` of them), query points (Q, 3), vertex ids
    (Q,), target steps (Q, 3), normalised."""
    from meshreg.image_render import augment_mask, framing_camera, render

    cam = framing_camera(verts.astype(np.float64), (cfg.res, cfg.res), yaw=rng.uniform(-cfg.yaw_range, cfg.yaw_range),
                         fill=cfg.fill, rng=rng, jitter=0.08)
    out = render(verts.astype(np.float64), faces, cam, rng)
    mask = augment_mask(out.mask, rng, rng.uniform(0.3, 1.0)) if rng.uniform() < 0.5 else out.mask
    shaded = cfg.shading and rng.uniform() >= cfg.shading_dropout  # no draw without shading: old streams hold
    inputs = network_input(mask, out.image if shaded else None, cfg)
    gt = normalised_truth(verts, cam)
    vid = rng.integers(0, len(verts), n_query)
    u = rng.uniform(0, 1, (n_query, 1)) ** 0.5
    sigma = rng.choice([0.005, 0.02, 0.06, 0.15], size=(n_query, 1))
    q = np.clip(u * gt[vid] + rng.normal(size=(n_query, 3)) * sigma, -1.2, 1.2)
    step = gt[vid] - q
    norm = np.linalg.norm(step, axis=1, keepdims=True)
    step = step * np.minimum(1.0, cfg.clip / np.maximum(norm, 1e-9))
    return inputs, q.astype(np.float32), vid.astype(np.int64), step.astype(np.float32)


def make_image_batch(pool, cfg: ImageLvdConfig, rng: np.random.Generator, batch: int, n_query: int = 2048):
    """Stacked tensors: inputs (B, C, R, R), q (B, Q, 3), vid (B, Q), target (B, Q, 3)."""
    items = [make_image_sample(pool.bodies[rng.integers(len(pool.bodies))], pool.faces, cfg, rng, n_query) for _ in range(batch)]
    return tuple(torch.from_numpy(np.stack(x)) for x in zip(*items))


def reference_mask(res: int) -> torch.Tensor:
    """(1, 1, res, res) a fixed stick-figure mask (head, torso, legs apart) for checking weights."""
    r, c = np.mgrid[:res, :res] / res * 2 - 1  # rows down, columns right, in [-1, 1]
    head = (r + 0.72) ** 2 + c ** 2 < 0.01
    torso = (np.abs(c) < 0.16) & (r > -0.62) & (r < 0.05)
    legs = (np.abs(np.abs(c) - 0.1 - 0.1 * (r - 0.05)) < 0.06) & (r >= 0.05) & (r < 0.85)
    return torch.from_numpy((head | torso | legs).astype(np.float32))[None, None]


def reference_prediction(model: ImageLVD, n: int = 16) -> np.ndarray:
    """(n, 3) the first n vertices the model predicts for reference_mask()."""
    return model.descend(reference_mask(model.cfg.res))[0][:n].double().numpy()
