"""Anny's linear blend skinning for any points: skinning-weight transfer through a registration
and re-posing of garments with the body (issue 4).

A point's skinning map in pose P is M(w) = sum_b w_b T_b(P), the blend of Anny's bone transforms
(4x4, rest space -> posed) with its weights w (J,). Re-posing a point x from pose P1 to P2 is
M2(w) M1(w)^-1 x. A garment vertex registered to body triangle t with barycentric coordinates beta
gets w = sum_k beta_k W[t_k]: blending the corners' weights is exactly blending their skinning maps,
since skinning is linear in the weights.

:func:`blend_skinning` is the same skinning in torch, differentiable, for the fits' inner loops (Anny's
own backend, warp, builds its kernel on every call: 4-5 ms a call on this CPU against ~1 ms here).
"""
from __future__ import annotations

import functools
import warnings

import numpy as np
import torch


@functools.lru_cache(maxsize=1)
def body_weights() -> np.ndarray:
    """(V, J) Anny's dense per-vertex bone weights (rows sum to 1; cached, do not modify)."""
    from meshreg.anny_data import anny_data

    d = anny_data()
    idx, w = d.vertex_bone_indices, d.vertex_bone_weights
    dense = np.zeros((len(idx), d.bone_count))
    np.add.at(dense, (np.repeat(np.arange(len(idx)), idx.shape[1]), idx.ravel()), w.ravel())
    return dense


def transfer_weights(face_ids: np.ndarray, bary: np.ndarray, body_faces: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(G, J) weights of points on body triangles (G,) at barycentrics (G, 3)."""
    w = body_weights() if weights is None else weights
    return np.einsum("gk,gkj->gj", bary, w[body_faces[face_ids]])


def bone_transforms(params) -> np.ndarray:
    """(J, 4, 4) Anny's bone transforms (rest space -> posed, canonical metres) for AnnyParams."""
    from meshreg.anny_params import rest_model
    from meshreg.kinematics import bone_transforms as chain

    ph, pose, rot, tr, _ = params.tensors(with_offsets=False)
    with torch.no_grad():
        transforms, _ = chain(pose, rot, tr, rest_model(ph)["rest_bone_poses"])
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


@functools.lru_cache(maxsize=8)
def sparse_weights(key: bytes = b"") -> tuple[torch.Tensor, torch.Tensor]:
    """Anny's skinning weights as sparse CSR matrices (K, J) and their transpose (J, K), float64, for the
    vertex indices packed in ``key`` (int64 bytes; empty: every vertex). Cached."""
    w = torch.as_tensor(body_weights())
    if key:
        w = w[torch.as_tensor(np.frombuffer(key, np.int64).copy())]
    coo = w.to_sparse_coo().coalesce()
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore")
        return coo.to_sparse_csr(), coo.t().coalesce().to_sparse_csr()


class _BlendSkinning(torch.autograd.Function):
    """out_v = M_v x_v + m_v with [M_v | m_v] = sum_j W_vj T_j[:3] (the blend of the bone transforms)."""

    @staticmethod
    def forward(ctx, rest, transforms, weights, weights_t):
        b, n_j, n_v = transforms.shape[0], transforms.shape[1], weights.shape[0]
        t12 = transforms[..., :3, :].reshape(b, n_j, 12).permute(1, 0, 2).reshape(n_j, b * 12)
        blend = (weights @ t12).reshape(n_v, b, 3, 4).permute(1, 0, 2, 3)  # (B, V, 3, 4)
        rot = blend[..., :3]
        ctx.save_for_backward(rest, rot, weights_t)
        ctx.batch = b
        return torch.matmul(rot, rest.expand(b, -1, -1)[..., None])[..., 0] + blend[..., 3]

    @staticmethod
    def backward(ctx, grad):
        rest, rot, weights_t = ctx.saved_tensors
        b = ctx.batch
        n_v, n_j = rest.shape[1], weights_t.shape[0]
        g_rest = g_t = None
        if ctx.needs_input_grad[0]:
            g_rest = torch.matmul(rot.transpose(-1, -2), grad[..., None])[..., 0]
            if rest.shape[0] == 1 and b > 1:
                g_rest = g_rest.sum(0, keepdim=True)
        if ctx.needs_input_grad[1]:
            g_blend = torch.cat([grad[..., :, None] * rest.expand(b, -1, -1)[..., None, :], grad[..., :, None]], -1)
            g12 = g_blend.reshape(b, n_v, 12).permute(1, 0, 2).reshape(n_v, b * 12)
            g_top = (weights_t @ g12).reshape(n_j, b, 3, 4).permute(1, 0, 2, 3)
            g_t = torch.cat([g_top, g_top.new_zeros(b, n_j, 1, 4)], -2)
        return g_rest, g_t, None, None


def blend_skinning(rest: torch.Tensor, transforms: torch.Tensor, vertices: np.ndarray | None = None) -> torch.Tensor:
    """Anny's linear blend skinning, differentiable: rest vertices (B or 1, K, 3) and bone transforms
    (B, J, 4, 4) -> posed vertices (B, K, 3), float64; ``vertices``: the indices (K,) of the rows of
    ``rest`` (default all of Anny's). Equal to Anny's own skinning to 1e-15 m."""
    key = b"" if vertices is None else np.asarray(vertices, np.int64).tobytes()
    weights, weights_t = sparse_weights(key)
    return _BlendSkinning.apply(rest.to(torch.float64).contiguous(), transforms.to(torch.float64).contiguous(), weights, weights_t)
