"""Training data for LVD, generated on the fly from Anny.

A pool of posed bodies (random phenotype, pose wideness uniform in [0, 1]) is drawn in batches and
refreshed as training goes; each sample turns one body into a scan as ``prepare`` would hand it over
(canonical metres, floor and stray points removed): any facing, full or single-view, 0-4 mm noise,
a few stray points left, and query points for random vertices, spread between the grid centre (where
the descent starts) and the vertex's true position, so the net learns every step of the descent.
"""
from __future__ import annotations

import numpy as np
import torch

from meshreg import geometry
from meshreg.methods.lvd.model import LvdConfig, distance_grid, normalise


class BodyPool:
    """Posed Anny bodies (P, V, 3) float32, metres; ``refresh`` replaces a share of them."""

    def __init__(self, size: int, rng: np.random.Generator, batch: int = 16, partial_share: float = 0.3):
        from meshreg import body

        self.rng, self.batch, self.partial_share = rng, batch, partial_share
        self.faces = body.faces()
        self.bodies = np.concatenate([self._draw() for _ in range(int(np.ceil(size / batch)))])[:size]

    def _draw(self) -> np.ndarray:
        from meshreg import body, poses

        ph = self.rng.uniform(0, 1, (self.batch, 6))
        ps = torch.cat([poses.angles_to_pose(poses.sample_pose_angles(self.rng, float(self.rng.uniform(0, 1))), body.bone_labels())
                        for _ in range(self.batch)])
        return body.pose_bodies(ph, ps).astype(np.float32)

    def refresh(self):
        """Swap one batch of bodies for new ones."""
        n = min(self.batch, len(self.bodies))
        k = self.rng.choice(len(self.bodies), n, replace=False)
        self.bodies[k] = self._draw()[:n]

    def scan(self, verts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A training scan (N, 3) of one posed body (V, 3)."""
        return scan_points(verts, self.faces, rng, partial_share=self.partial_share)


class HandPool(BodyPool):
    """Posed right hands (P, H, 3) float32, metres (the ``anny-hand`` template's vertices): random
    phenotype, finger curls and wrist turn (:func:`meshreg.hands.hand_pose`); the arm stays at rest."""

    def __init__(self, size: int, rng: np.random.Generator, batch: int = 16):
        from meshreg import body

        super().__init__(size, rng, batch)
        self.faces = body.hand_subset("R")[1]

    def _draw(self) -> np.ndarray:
        from meshreg import hands

        ph = self.rng.uniform(0, 1, (self.batch, 6))
        ps = torch.cat([hands.hand_pose(self.rng) for _ in range(self.batch)])
        return hands.posed_hands(ph, ps).astype(np.float32)

    def scan(self, verts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A hand scan (N, 3): 8k points, 30% single-view, 0-1.5 mm noise, stray points in 20%."""
        from meshreg import hands

        pts, _ = hands.hand_scan(verts.astype(np.float64), rng, 8000, partial=rng.uniform() < 0.3,
                                 noise_m=rng.uniform(0, 0.0015))
        if rng.uniform() < 0.2:
            lo, hi = verts.min(0) - 0.03, verts.max(0) + 0.03
            pts = np.vstack([pts, rng.uniform(lo, hi, (int(rng.integers(1, 30)), 3))])
        return pts


def scan_points(verts: np.ndarray, faces: np.ndarray, rng: np.random.Generator, n_points: int = 12000,
                partial_share: float = 0.3) -> np.ndarray:
    """A noisy scan (N, 3) of posed vertices (V, 3): full or single-view, with a few stray points."""
    from meshreg.synth import visible_from

    partial = rng.uniform() < partial_share
    pts, fid, _ = geometry.sample_surface(verts.astype(np.float64), faces, n_points * (3 if partial else 1), rng)
    if partial:
        nrm = geometry.face_normals(verts.astype(np.float64), faces)[fid]
        pts = pts[visible_from(pts, nrm, rng.uniform(-180, 180))]
    pts = pts + rng.normal(size=pts.shape) * rng.uniform(0, 0.004) / np.sqrt(3)
    if rng.uniform() < 0.2:
        lo, hi = verts.min(0) - 0.2, verts.max(0) + 0.2
        pts = np.vstack([pts, rng.uniform(lo, hi, (int(rng.integers(1, 30)), 3))])
    return pts


def make_sample(verts: np.ndarray, scan, cfg: LvdConfig, rng: np.random.Generator, n_query: int = 2048):
    """One training sample from posed vertices (V, 3); ``scan(verts, rng)`` samples the points.

    Returns grid (C, R, R, R), query points (Q, 3), vertex ids (Q,), target steps (Q, 3), all normalised.
    """
    yaw = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    v = verts.astype(np.float64) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]).T
    pts = scan(v, rng)
    pn, centre = normalise(pts, cfg)
    gt = (v - centre) / cfg.extent
    grid = distance_grid(pn, cfg)
    vid = rng.integers(0, len(v), n_query)
    # positions along the descent: between the start (0) and the truth, plus noise of mixed scales
    u = rng.uniform(0, 1, (n_query, 1)) ** 0.5
    sigma = rng.choice([0.005, 0.02, 0.06, 0.15], size=(n_query, 1))
    q = u * gt[vid] + rng.normal(size=(n_query, 3)) * sigma
    q = np.clip(q, -1, 1)
    step = gt[vid] - q
    norm = np.linalg.norm(step, axis=1, keepdims=True)
    step = step * np.minimum(1.0, cfg.clip / np.maximum(norm, 1e-9))
    return grid, q.astype(np.float32), vid.astype(np.int64), step.astype(np.float32)


def make_batch(pool: BodyPool, cfg: LvdConfig, rng: np.random.Generator, batch: int, n_query: int = 2048):
    """Stacked tensors: grid (B, C, R, R, R), q (B, Q, 3), vid (B, Q), target (B, Q, 3)."""
    items = [make_sample(pool.bodies[rng.integers(len(pool.bodies))], pool.scan, cfg, rng, n_query) for _ in range(batch)]
    return tuple(torch.from_numpy(np.stack(x)) for x in zip(*items))
