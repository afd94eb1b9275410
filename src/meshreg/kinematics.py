"""Anny's forward kinematics (``local-ref`` pose, the placement in the root's slot) with an analytic backward.

The same chain as Anny's ``get_bone_transforms`` (``anny.utils.kinematics.forward_kinematic``), in
numpy, level by level down the kinematic tree, with the gradient written out: Anny's version
records ~150 small autograd operations per call, which made it a third of a fit's evaluation
(3.0 ms with its backward on this CPU, against ~1.5 ms here; `benchmarks/eval_speed.py`). Notation as Anny's, per bone c with
parent p:

- rest pose P_c = [R_c | h_c]; reference orientation U_c (a constant of the model);
- delta D_c: the rotation of ``pose[c]`` (the root's: ``rotation``, with ``translation``);
- W_0 = [U_0^T D_0 U_0 | U_0^T t],  W_c = W_p [U_p^T D_c U_c | U_p^T A_p (h_c - h_p)],
  A_p = U_p R_p^T (A_0 = I): the posed bone poses;
- T_c = W_c P_c^-1: the skinning transforms.
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from meshreg.rotations import SMALL_ANGLE  # radians: below this the rotation vector map is first order (R = I + [theta]x), so is its derivative here


@functools.lru_cache(maxsize=1)
def _chain() -> dict:
    """The model's constants: parents (J,), reference orientations (J, 3, 3), the depth levels
    as (bone indices, their parents), root excluded."""
    from meshreg.anny_data import anny_data

    d = anny_data()
    order, parent = d.chain_order, d.chain_parent
    levels = [(order[a:b], parent[order[a:b]]) for a, b in d.chain_levels[1:]]
    return {"parent": parent, "U": d.reference_bone_orientations, "levels": levels}


def _rotvec_to_rotmat(theta: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) (:func:`meshreg.rotations.rotvec_to_rotmat`: Rodrigues; first order below SMALL_ANGLE)."""
    from meshreg.rotations import rotvec_to_rotmat

    with torch.no_grad():
        return rotvec_to_rotmat(torch.as_tensor(theta)).numpy()


def _rotvec_grad(theta: np.ndarray, rot: np.ndarray, g_rot: np.ndarray) -> np.ndarray:
    """Gradient (N, 3) with respect to rotation vectors (N, 3) of a loss whose gradient with respect
    to their matrices (N, 3, 3) ``rot`` is ``g_rot``: dR/dtheta_i = (theta_i [theta]x +
    [theta x ((I - R) e_i)]x) R / |theta|^2 (Gallego and Yezzi 2015), [e_i]x below SMALL_ANGLE."""
    axial = _axial(g_rot @ np.swapaxes(rot, -1, -2))  # <G, S R> = <G R^T, S>, and <Q, [w]x> = w . axial(Q)
    phi2 = np.square(theta).sum(-1)
    small = phi2 < SMALL_ANGLE**2
    i_minus_r = np.eye(3) - rot  # column i: (I - R) e_i
    v = np.cross(theta[:, None, :], np.swapaxes(i_minus_r, -1, -2))  # (N, i, 3): theta x ((I - R) e_i)
    exact = (theta * (theta * axial).sum(-1, keepdims=True) + np.einsum("nik,nk->ni", v, axial)) / np.where(small, 1.0, phi2)[:, None]
    return np.where(small[:, None], _axial(g_rot), exact)  # roma's first order map R = I + [theta]x: d/dtheta_i = [e_i]x


def _axial(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N, 3): the w with <Q, [x]x> = w . x for every x."""
    return np.stack([q[:, 2, 1] - q[:, 1, 2], q[:, 0, 2] - q[:, 2, 0], q[:, 1, 0] - q[:, 0, 1]], -1)


def _forward(pose: np.ndarray, rotation: np.ndarray, translation: np.ndarray, rest: np.ndarray) -> dict:
    """The chain on numpy arrays: (B, J, 3), (B, 3), (B, 3), (B, J, 4, 4) -> the intermediates and
    ``T``, ``W`` (B, J, 4, 4)."""
    c = _chain()
    par, U = c["parent"], c["U"]
    b, n_j = pose.shape[:2]
    R, h = rest[..., :3, :3], rest[..., :3, 3]
    D = _rotvec_to_rotmat(np.concatenate([rotation[:, None], pose[:, 1:]], 1))  # (B, J, 3, 3)
    h_off = h - h[:, par]
    A = U @ np.swapaxes(R, -1, -2)
    A[:, 0] = np.eye(3)
    q_off = _mv(A[:, par], h_off)
    Upt = np.swapaxes(U[par], -1, -2)  # (J, 3, 3): U_p^T
    L = Upt @ D @ U  # the root's too: its parent is itself
    a = _mv(Upt, q_off)
    WR = np.empty((b, n_j, 3, 3))
    Wt = np.empty((b, n_j, 3))
    WR[:, 0] = L[:, 0]
    Wt[:, 0] = translation @ U[0]  # U_0^T t
    for idx, p in c["levels"]:
        WR[:, idx] = WR[:, p] @ L[:, idx]
        Wt[:, idx] = _mv(WR[:, p], a[:, idx]) + Wt[:, p]
    TR = WR @ np.swapaxes(R, -1, -2)
    Tt = Wt - _mv(TR, h)
    return {"R": R, "h": h, "D": D, "h_off": h_off, "A": A, "L": L, "a": a, "WR": WR, "TR": TR,
            "T": _homogeneous(TR, Tt), "W": _homogeneous(WR, Wt)}


def _mv(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrices times (..., 3) vectors."""
    return (m @ v[..., None])[..., 0]


def _homogeneous(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = rot, trans, 1.0
    return out


def _backward(f: dict, pose: np.ndarray, rotation: np.ndarray, gT: np.ndarray | None, gW: np.ndarray | None):
    """Gradients (pose (B, J, 3), rotation (B, 3), translation (B, 3), rest (B, J, 4, 4)) from those of
    the outputs T and W (B, J, 4, 4), either None (zero)."""
    c = _chain()
    par, U = c["parent"], c["U"]
    R, h, WR, TR, L, a = f["R"], f["h"], f["WR"], f["TR"], f["L"], f["a"]
    b, n_j = pose.shape[:2]
    gWR, gWt = np.zeros((b, n_j, 3, 3)), np.zeros((b, n_j, 3))
    gR, gh = np.zeros((b, n_j, 3, 3)), np.zeros((b, n_j, 3))
    if gT is not None:  # T = [W^R R^T | W^t - W^R R^T h]
        gTt = gT[..., :3, 3]
        g_tr = gT[..., :3, :3] - gTt[..., :, None] * h[..., None, :]
        gWR += g_tr @ R
        gR += np.swapaxes(g_tr, -1, -2) @ WR
        gWt += gTt
        gh -= _mv(np.swapaxes(TR, -1, -2), gTt)
    if gW is not None:
        gWR += gW[..., :3, :3]
        gWt += gW[..., :3, 3]
    gL, ga = np.zeros_like(gWR), np.zeros_like(gWt)
    for idx, p in reversed(c["levels"]):  # W^R_c = W^R_p L_c, W^t_c = W^R_p a_c + W^t_p
        wpt = np.swapaxes(WR[:, p], -1, -2)
        gL[:, idx] = wpt @ gWR[:, idx]
        ga[:, idx] = _mv(wpt, gWt[:, idx])
        back = gWR[:, idx] @ np.swapaxes(L[:, idx], -1, -2) + gWt[:, idx, :, None] * a[:, idx, None, :]
        np.add.at(gWR, (slice(None), p), back)  # siblings share a parent
        np.add.at(gWt, (slice(None), p), gWt[:, idx])
    gL[:, 0] = gWR[:, 0]
    g_translation = gWt[:, 0] @ U[0].T  # W^t_0 = U_0^T t
    gD = U[par] @ gL @ np.swapaxes(U, -1, -2)  # L = U_p^T D U
    gq = _mv(U[par], ga)  # a = U_p^T q, q = A_p h_off
    gq[:, 0] = 0.0
    gh_off = _mv(np.swapaxes(f["A"][:, par], -1, -2), gq)
    gA = np.zeros_like(gR)
    np.add.at(gA, (slice(None), par), gq[..., :, None] * f["h_off"][..., None, :])
    gR[:, 1:] += np.swapaxes(gA[:, 1:], -1, -2) @ U[1:]  # A = U R^T (A_0 = I)
    gh_off[:, 0] = 0.0
    gh += gh_off
    np.add.at(gh, (slice(None), par), -gh_off)
    theta = np.concatenate([rotation[:, None], pose[:, 1:]], 1).reshape(-1, 3)
    g_theta = _rotvec_grad(theta, f["D"].reshape(-1, 3, 3), gD.reshape(-1, 3, 3)).reshape(b, n_j, 3)
    g_pose = g_theta.copy()
    g_pose[:, 0] = 0.0  # the root's pose slot is ignored
    g_rest = np.zeros((b, n_j, 4, 4))
    g_rest[..., :3, :3], g_rest[..., :3, 3] = gR, gh
    return g_pose, g_theta[:, 0], g_translation, g_rest


def local_ref_rotations(bone_poses: np.ndarray) -> np.ndarray:
    """The chain inverted: posed bone poses (..., J, 4, 4) -> the local-ref rotations D (..., J, 3, 3)
    that put them there, D_c = U_p W^R_p^T W^R_c U_c^T and D_0 = U_0 W^R_0 U_0^T (the placement's
    rotation). Anny's ``get_pose_parameterization(..., "local-ref")`` rotations, to rounding."""
    c = _chain()
    par, U = c["parent"], c["U"]
    WR = np.asarray(bone_poses, np.float64)[..., :3, :3]
    D = U[par] @ np.swapaxes(WR[..., par, :, :], -1, -2) @ WR @ np.swapaxes(U, -1, -2)
    D[..., 0, :, :] = U[0] @ WR[..., 0, :, :] @ U[0].T
    return D


class _Kinematics(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pose, rotation, translation, rest):
        b = pose.shape[0]
        rest_b = rest.expand(b, -1, -1, -1) if rest.shape[0] == 1 and b > 1 else rest
        arrays = [t.detach().numpy() for t in (pose, rotation, translation, rest_b)]
        f = _forward(*arrays)
        ctx.f, ctx.arrays, ctx.rest_batch = f, arrays[:2], rest.shape[0]
        ctx.set_materialize_grads(False)
        return torch.from_numpy(f["T"]), torch.from_numpy(f["W"])

    @staticmethod
    def backward(ctx, gT, gW):
        g = _backward(ctx.f, *ctx.arrays, None if gT is None else gT.numpy(), None if gW is None else gW.numpy())
        g_pose, g_rot, g_tr, g_rest = (torch.from_numpy(np.ascontiguousarray(x)) for x in g)
        if ctx.rest_batch == 1 and g_rest.shape[0] > 1:
            g_rest = g_rest.sum(0, keepdim=True)
        return g_pose, g_rot, g_tr, g_rest


def bone_transforms(pose: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor,
                    rest_bone_poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Anny's kinematics, differentiable: pose (B, J, 3) local-ref rotation vectors (the root's ignored),
    rotation (B, 3) and translation (B, 3) in the root's slot, rest bone poses (B or 1, J, 4, 4) ->
    (skinning transforms, posed bone poses), each (B, J, 4, 4) float64. Equal to Anny's
    ``get_bone_transforms`` on :func:`meshreg.anny_params.pose_matrices` to 1e-15."""
    f64 = lambda t: t.to(torch.float64).contiguous()
    return _Kinematics.apply(f64(pose), f64(rotation), f64(translation), f64(rest_bone_poses))
