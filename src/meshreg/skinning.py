"""Anny's linear blend skinning for any points: skinning-weight transfer through a registration
and re-posing of garments with the body (issue 4).

A point's skinning map in pose P is M(w) = sum_b w_b T_b(P), the blend of Anny's bone transforms
(4x4, rest space -> posed) with its weights w (J,). Re-posing a point x from pose P1 to P2 is
M2(w) M1(w)^-1 x. A garment vertex registered to body triangle t with barycentric coordinates beta
gets w = sum_k beta_k W[t_k]: blending the corners' weights is exactly blending their skinning maps,
since skinning is linear in the weights.
"""
from __future__ import annotations

import functools

import numpy as np
import torch


@functools.lru_cache(maxsize=1)
def body_weights() -> np.ndarray:
    """(V, J) Anny's dense per-vertex bone weights (rows sum to 1; cached, do not modify)."""
    from meshreg import body

    m = body.anny_model()
    idx, w = m.vertex_bone_indices.numpy(), m.vertex_bone_weights.numpy()
    dense = np.zeros((len(idx), m.bone_count))
    np.add.at(dense, (np.repeat(np.arange(len(idx)), idx.shape[1]), idx.ravel()), w.ravel())
    return dense


def transfer_weights(face_ids: np.ndarray, bary: np.ndarray, body_faces: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(G, J) weights of points on body triangles (G,) at barycentrics (G, 3)."""
    w = body_weights() if weights is None else weights
    return np.einsum("gk,gkj->gj", bary, w[body_faces[face_ids]])


def bone_transforms(params) -> np.ndarray:
    """(J, 4, 4) Anny's bone transforms (rest space -> posed, canonical metres) for AnnyParams."""
    from meshreg import body
    from meshreg.anny_params import pose_matrices, rest_model

    m = body.anny_model()
    ph, pose, rot, tr, _ = params.tensors(with_offsets=False)
    with torch.no_grad(), body._quiet():
        transforms, _ = m.get_bone_transforms(pose_matrices(pose, rot, tr), rest_model(ph)["rest_bone_poses"])
    return transforms[0].numpy()


def skin(points: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """(P, 3) rest-space points posed by their weights (P, J) and bone transforms (J, 4, 4)."""
    m = np.einsum("pj,jab->pab", weights, transforms)
    return np.einsum("pab,pb->pa", m[:, :3, :3], points) + m[:, :3, 3]


def repose(points: np.ndarray, weights: np.ndarray, from_transforms: np.ndarray, to_transforms: np.ndarray) -> np.ndarray:
    """(P, 3) points posed with ``from_transforms`` moved to ``to_transforms`` (each (J, 4, 4))."""
    m1 = np.einsum("pj,jab->pab", weights, from_transforms)
    m2 = np.einsum("pj,jab->pab", weights, to_transforms)
    rest = np.einsum("pab,pb->pa", np.linalg.inv(m1[:, :3, :3]), points - m1[:, :3, 3])
    return np.einsum("pab,pb->pa", m2[:, :3, :3], rest) + m2[:, :3, 3]
