"""Synthetic hands (issue 3, item 5): Anny's right hand with random finger curls, as training data
for the hand LVD and as the hand benchmark's ground truth.

A hand pose bends each finger joint toward the palm (about the axis across the finger, in the palm's
plane) and turns the wrist within its limits; the rest of the body stays at rest. The hand is cut from
the posed body by :func:`meshreg.body.hand_subset` (the ``anny-hand`` template's 1,602 vertices).
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from meshreg import body, geometry, poses

FINGER_JOINTS = [f"finger{f}-{j}.R" for f in range(1, 6) for j in (1, 2, 3)]


@functools.lru_cache(maxsize=1)
def curl_axes() -> dict:
    """{finger bone: unit axis (3,)} about which a positive angle bends it toward the palm (rest pose)."""
    from meshreg.rotations import rotvec_to_rotmat

    m = body.anny_model()
    labels = m.bone_labels
    heads = body.rest_bone_heads()
    idx, _ = body.hand_subset("R")
    centre = body.rest_vertices()[idx].mean(axis=0)
    palm = np.array([heads[labels.index(f"metacarpal{k}.R")] for k in (1, 2, 3, 4)] + [heads[labels.index("wrist.R")]])
    n = np.linalg.svd(palm - palm.mean(0))[2][2]  # palm normal, up to sign
    axes = {}
    for b in FINGER_JOINTS:
        f, j = int(b[6]), int(b[8])
        head = heads[labels.index(b)]
        tip = heads[labels.index(f"finger{f}-{j + 1}.R")] if j < 3 else head + (head - heads[labels.index(f"finger{f}-{j - 1}.R")])
        d = tip - head
        a = np.cross(d, n)
        a /= np.linalg.norm(a)
        moved = head + rotvec_to_rotmat(torch.as_tensor(a * 0.5)).numpy() @ d
        axes[b] = -a if np.linalg.norm(moved - centre) > np.linalg.norm(tip - centre) else a  # toward the hand's centre
    return axes


def hand_pose(rng: np.random.Generator, curl: float | None = None) -> torch.Tensor:
    """(1, J, 4, 4) Anny pose: the wrist within +-30 / 15 / 20 degrees and each finger joint bent
    toward the palm by curl x U(0.6, 1) x 90 degrees (the thumb 50), spread +-10 degrees at the base.
    curl None: per finger, a random curl in [0, 1] (half the time one curl for the whole hand)."""
    if curl is None:
        whole = rng.uniform() < 0.5
        c = rng.uniform(0, 1)
        curls = {f: (c if whole else rng.uniform(0, 1)) for f in range(1, 6)}
    else:
        curls = {f: curl for f in range(1, 6)}
    angles = {"wrist.R": np.deg2rad([rng.uniform(-30, 30), rng.uniform(-15, 15), rng.uniform(-20, 20)])}
    for b, a in curl_axes().items():
        f = int(b[6])
        bend = rng.uniform(0.6, 1.0) * curls[f] * np.deg2rad(90 if f != 1 else 50)
        spread = np.deg2rad(rng.uniform(-10, 10)) if b.endswith("-1.R") else 0.0
        angles[b] = a * bend + np.array([0.0, 0.0, spread])
    return poses.angles_to_pose(angles, body.bone_labels())


def posed_hands(phenotypes: np.ndarray, pose: torch.Tensor) -> np.ndarray:
    """(B, H, 3) metres: the right hands of Anny bodies with phenotypes (B, 6) and poses (B, J, 4, 4)."""
    idx, _ = body.hand_subset("R")
    return body.pose_bodies(phenotypes, pose)[:, idx]


def hand_scan(hand: np.ndarray, rng: np.random.Generator, n_points: int = 20_000, partial: bool = False,
              noise_m: float = 0.001, pixel: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) and normals (N, 3) sampled on a posed hand (H, 3), with Gaussian noise of RMS
    ``noise_m``; ``partial``: only what one view (random yaw) sees."""
    from meshreg.synth import visible_from

    _, faces = body.hand_subset("R")
    pts, fid, _ = geometry.sample_surface(hand, faces, n_points * (3 if partial else 1), rng)
    nrm = geometry.face_normals(hand, faces)[fid]
    if partial:
        keep = visible_from(pts, nrm, rng.uniform(-180, 180), pixel=pixel)
        pts, nrm = pts[keep], nrm[keep]
    return pts + rng.normal(size=pts.shape) * noise_m / np.sqrt(3), nrm
