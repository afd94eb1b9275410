"""The Anny fit (issue 6): the forward model, parameter recovery, the pose prior, re-posing,
Anny+D offsets, the parameter file, and the fit/repose CLI."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from meshreg.errors import MeshregError


def _truth(seed, wideness=0.35, units_scale=1.0):
    """An AnnyParams drawn like the synthetic data: phenotype, pose within limits, any facing."""
    import roma

    from meshreg import body, poses
    from meshreg.anny_params import AnnyParams

    rng = np.random.default_rng(seed)
    angles = poses.sample_pose_angles(rng, wideness)
    rot = poses.angles_to_pose(angles, body.bone_labels())[0, :, :3, :3]
    pose = roma.rotmat_to_rotvec(rot).numpy()
    return AnnyParams(rng.uniform(0, 1, 6), pose, np.r_[0.0, 0.0, rng.uniform(-np.pi, np.pi)], rng.normal(0, 0.3, 3)), angles


def _angle_deg(a, b):
    import roma

    ra, rb = roma.rotvec_to_rotmat(torch.as_tensor(a)), roma.rotvec_to_rotmat(torch.as_tensor(b))
    r = ra.transpose(-1, -2) @ rb
    return np.degrees(np.arccos(np.clip((r.diagonal(dim1=-2, dim2=-1).sum(-1).numpy() - 1) / 2, -1, 1)))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_is_anny(anny, dtype):
    """Our differentiable forward (placement in the root's slot) reproduces Anny's own output."""
    from meshreg import body
    from meshreg.anny_params import forward, pose_matrices

    truth, _ = _truth(1, 0.8)
    ph, pose, rot, tr, _ = truth.tensors()
    ref = body.pose_bodies(truth.phenotype[None], pose_matrices(pose, rot, tr))[0]
    out = forward(ph.to(dtype), pose.to(dtype), rot.to(dtype), tr.to(dtype))[0].numpy()
    assert np.abs(out - ref).max() < (1e-4 if dtype == torch.float32 else 1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_on_a_vertex_subset_is_the_full_bodys_rows(anny, dtype):
    """forward(..., vertices=idx) gives the full body's rows idx, and the same gradients, with the
    rest model precomputed or not (the fit's losses see a subset to save time)."""
    from meshreg.anny_fit import fit_vertices
    from meshreg.anny_params import forward, rest_model

    truth, _ = _truth(2, 0.8)
    idx = fit_vertices(3000)
    assert len(idx) == 3000 and np.all(np.diff(idx) > 0) and fit_vertices(0) is None and fit_vertices(10**6) is None
    grads = []
    for vertices in (None, idx, "rest"):
        ph, pose, rot, tr = truth.tensors(with_offsets=False)[:4]
        ph, pose = ph.to(dtype).clone().requires_grad_(), pose.to(dtype).clone().requires_grad_()
        if isinstance(vertices, str):
            out = forward(ph, pose, rot.to(dtype), tr.to(dtype), rest=rest_model(ph.detach(), idx), vertices=idx)[0]
        else:
            out = forward(ph, pose, rot.to(dtype), tr.to(dtype), vertices=vertices)[0]
            out = out if vertices is not None else out[idx]
        out.square().sum().backward()
        grads.append((out.detach(), None if ph.grad is None else ph.grad, pose.grad))
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    for out, g_ph, g_pose in grads[1:]:
        assert (out - grads[0][0]).abs().max() < tol
        assert (g_pose - grads[0][2]).abs().max() < tol * 10
    assert (grads[1][1] - grads[0][1]).abs().max() < tol * 10


@pytest.mark.parametrize("batch, subset", [(1, False), (3, False), (2, True)])
def test_blend_skinning_is_annys_with_its_gradients(anny, batch, subset):
    """skinning.blend_skinning (our torch skinning of the fits' inner loop) gives Anny's own skinned
    vertices and the same gradients for the rest vertices and the bone transforms, batched and on a
    vertex subset (rest vertices shared by the batch, as in forward)."""
    from meshreg import body
    from meshreg.anny_fit import fit_vertices
    from meshreg.anny_params import _bone_transforms, rest_model
    from meshreg.skinning import blend_skinning

    m = body.anny_model()
    gen = torch.Generator().manual_seed(3)
    idx = fit_vertices(3000) if subset else None
    ph = torch.rand(1, 6, generator=gen, dtype=torch.float64)
    pose = 0.3 * torch.randn(batch, m.bone_count, 3, generator=gen, dtype=torch.float64)
    rest = rest_model(ph, idx)
    transforms = _bone_transforms(pose, torch.randn(batch, 3, generator=gen, dtype=torch.float64),
                                  torch.randn(batch, 3, generator=gen, dtype=torch.float64), rest)[0]
    w = torch.randn(batch, rest["rest_vertices"].shape[1], 3, generator=gen, dtype=torch.float64)
    results = []
    for ours in (False, True):
        x = rest["rest_vertices"].clone().requires_grad_()
        t = transforms.clone().requires_grad_()
        if ours:
            out = blend_skinning(x, t, idx)
        else:
            sel = slice(None) if idx is None else torch.as_tensor(idx)
            out = m._skinning_method(x.expand(batch, -1, -1), bone_weights=m.vertex_bone_weights[sel][None],
                                     bone_indices=m.vertex_bone_indices[sel][None], bone_transforms=t)
        (out * w).sum().backward()
        results.append((out.detach(), x.grad, t.grad))
    for a, b in zip(results[1], results[0]):
        assert a.shape == b.shape and (a - b).abs().max() < 1e-12 * max(1.0, float(b.abs().max()))


@pytest.mark.parametrize("batch, subset", [(1, False), (3, False), (2, True)])
def test_rest_model_is_annys_with_its_gradient(anny, batch, subset):
    """rest_model (Anny's coefficients as a polynomial in each anchor cell) gives Anny's own rest
    vertices and bones and autograd's gradient through Anny's operations, also at the ends of the
    phenotype range, on an anchor, and on a vertex subset."""
    from meshreg import body
    from meshreg.anny_fit import fit_vertices
    from meshreg.anny_params import rest_model

    m = body.anny_model()
    gen = torch.Generator().manual_seed(6)
    idx = fit_vertices(3000) if subset else None
    ph = torch.rand(batch, 6, generator=gen, dtype=torch.float64)
    ph[0, 1], ph[0, 2], ph[-1, 3] = 1.0, 0.0, 0.5  # the range's ends, and an anchor (the slope below it, as Anny's)
    ph.requires_grad_()
    sel = slice(None) if idx is None else torch.as_tensor(idx)
    w_v = torch.randn(batch, m.template_vertices.shape[0], 3, generator=gen, dtype=torch.float64)[:, sel]
    w_p = torch.randn(batch, m.bone_count, 4, 4, generator=gen, dtype=torch.float64)
    _, p, lc, fa = m.get_tensor_inputs(None, ph, None, None)
    ref = m.get_rest_model(m._get_phenotype_blendshape_coefficients(p, lc, fa))
    ref = {**ref, "rest_vertices": ref["rest_vertices"][:, sel]}
    ours = rest_model(ph, idx)
    results = []
    for out in (ref, ours):
        g = torch.autograd.grad((out["rest_vertices"] * w_v).sum() + (out["rest_bone_poses"] * w_p).sum(), ph)[0]
        results.append((out["rest_vertices"].detach(), out["rest_bone_poses"].detach(), g))
    for a, b in zip(results[1], results[0]):
        assert a.shape == b.shape and (a - b).abs().max() < 1e-9 * max(1.0, float(b.abs().max()))


def test_rest_model_across_cells_and_outside_the_range(anny):
    """One batch whose phenotypes lie in different anchor cells, on inner anchors (age 1/3, muscle
    0.5: the segment below, as Anny's interpolation) and outside the range (clamped, no slope there):
    Anny's vertices and gradient in float64 and from float32 input, every gradient finite."""
    from meshreg import body
    from meshreg.anny_params import _cell, _cell_weights, rest_model

    m = body.anny_model()
    ph = torch.tensor([[0.2, 0.1, 0.3, 0.7, 0.4, 0.9], [0.8, 0.9, 0.8, 0.2, 0.6, 0.1],
                       [0.5, 1 / 3, 0.5, 0.5, 0.0, 1.0], [-0.2, 1.3, 0.5, 1.5, -1.0, 0.5]], dtype=torch.float64)
    assert len({_cell_weights(p)[0] for p in ph.numpy()}) == 4  # four different cells
    assert all(0 < len(_cell(_cell_weights(p)[0])["sets"]) < 64 for p in ph.numpy())
    gen = torch.Generator().manual_seed(7)
    w = torch.randn(4, m.template_vertices.shape[0], 3, generator=gen, dtype=torch.float64)
    def anny_rest(x):
        _, p, lc, fa = m.get_tensor_inputs(None, x, None, None)
        return m.get_rest_model(m._get_phenotype_blendshape_coefficients(p, lc, fa))["rest_vertices"]

    grads = []  # float32 rounds 1/3 up into the next cell: its reference is Anny's at the rounded values
    ours = lambda x: rest_model(x)["rest_vertices"]
    for fn, x0 in ((anny_rest, ph), (ours, ph), (anny_rest, ph.float().double()), (ours, ph.float())):
        x = x0.clone().requires_grad_()
        v = fn(x)
        (v * w).sum().backward()
        assert torch.isfinite(x.grad).all()
        grads.append((v.detach().double(), x.grad.double()))
    (v_ref, g_ref), (v_ours, g_ours), (v_ref32, g_ref32), (v_32, g_32) = grads
    assert (v_ours - v_ref).abs().max() < 1e-12 and (g_ours - g_ref).abs().max() < 1e-9 * g_ref.abs().max()
    assert (g_ours[3, [0, 1, 3, 4]] == 0).all() and (g_ours[3, [2, 5]] != 0).all()  # clamped, and inside
    assert (v_32 - v_ref32).abs().max() < 1e-6 and (g_32 - g_ref32).abs().max() < 1e-6 * g_ref32.abs().max()


@pytest.mark.parametrize("batch", [1, 3])
def test_kinematics_are_annys_with_their_gradients(anny, batch):
    """kinematics.bone_transforms (our chain with its analytic backward) gives Anny's own skinning
    transforms and posed bone poses, and the same gradients for the pose, the placement and the
    phenotype (through the rest bones), with bones at rest and one turned by 1e-8 rad (roma's
    first-order branch), batched on one shared rest model or on one per body."""
    from meshreg import body
    from meshreg.anny_params import pose_matrices, rest_model
    from meshreg.kinematics import bone_transforms

    m = body.anny_model()
    gen = torch.Generator().manual_seed(5)
    ph = torch.rand(batch, 6, generator=gen, dtype=torch.float64).requires_grad_()
    pose = 0.4 * torch.randn(batch, m.bone_count, 3, generator=gen, dtype=torch.float64)
    pose[0, 5], pose[-1, 7] = 0.0, 1e-8
    pose.requires_grad_()
    rot, tr = (torch.randn(batch, 3, generator=gen, dtype=torch.float64).requires_grad_() for _ in range(2))
    w_t, w_p = (torch.randn(batch, m.bone_count, 4, 4, generator=gen, dtype=torch.float64) for _ in range(2))
    results = []
    for ours in (False, True):
        rest = rest_model(ph)["rest_bone_poses"]
        t, p = bone_transforms(pose, rot, tr, rest) if ours else m.get_bone_transforms(pose_matrices(pose, rot, tr), rest)
        grads = torch.autograd.grad((t * w_t).sum() + (p * w_p).sum(), [ph, pose, rot, tr])
        results.append((t.detach(), p.detach(), *grads))
    for a, b in zip(results[1], results[0]):
        assert a.shape == b.shape and (a - b).abs().max() < 1e-12 * max(1.0, float(b.abs().max()))
    shared = [rest_model(ph[:1].detach())["rest_bone_poses"].requires_grad_() for _ in range(2)]  # one for the batch
    t = bone_transforms(pose.detach(), rot.detach(), tr.detach(), shared[0])[0]
    ref = m.get_bone_transforms(pose_matrices(pose.detach(), rot.detach(), tr.detach()), shared[1].expand(batch, -1, -1, -1))[0]
    (t * w_t).sum().backward()
    (ref * w_t).sum().backward()
    assert (t - ref).abs().max() < 1e-12 and (shared[0].grad - shared[1].grad).abs().max() < 1e-10


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_posed_joints_are_annys_skeleton(anny, dtype):
    """posed_joints gives Anny's own posed bone heads, differentiably (finite gradients)."""
    from meshreg import body
    from meshreg.anny_params import pose_matrices, posed_joints

    truth, _ = _truth(3, 0.8)
    ph, pose, rot, tr, _ = truth.tensors()
    with torch.no_grad():
        ref = body.anny_model()(pose_parameters=pose_matrices(pose, rot, tr), phenotype_kwargs=ph)["bone_poses"][0, :, :3, 3].numpy()
    pose = pose.to(dtype).clone().requires_grad_()
    out = posed_joints(ph.to(dtype), pose, rot.to(dtype), tr.to(dtype))[0]
    assert np.abs(out.detach().numpy() - ref).max() < (1e-4 if dtype == torch.float32 else 1e-9)
    assert np.abs(truth.joints(canonical=True) - ref).max() < 1e-9
    out.square().sum().backward()
    assert torch.isfinite(pose.grad).all() and pose.grad.abs().max() > 0


def test_fit_joints_recovers_a_skeleton(anny):
    """Fitting pose and placement to a posed body's bone heads from the rest pose, turned away,
    puts the skeleton back within a few centimetres and the body's surface near the truth."""
    import dataclasses

    from meshreg.anny_fit import fit_joints

    truth, _ = _truth(5, 0.35)
    start = dataclasses.replace(truth, pose=np.zeros_like(truth.pose), rotation=truth.rotation + [0.0, 0.0, 0.6])
    fit = fit_joints(start, truth.joints(canonical=True))
    rms = np.sqrt(np.square(fit.joints(canonical=True) - truth.joints(canonical=True)).sum(1).mean())
    v2v = np.linalg.norm(fit.vertices(canonical=True) - truth.vertices(canonical=True), axis=1).mean()
    v2v_start = np.linalg.norm(start.vertices(canonical=True) - truth.vertices(canonical=True), axis=1).mean()
    assert rms < 0.02 and v2v < 0.3 * v2v_start, (rms, v2v, v2v_start)


def test_linear_rest_model_matches_anny_near_its_phenotype(anny):
    """The linearised rest model is Anny's at its phenotype, close nearby, and differentiable;
    at the top of the phenotype range it differentiates backwards."""
    from meshreg.anny_params import linear_rest_model, rest_model

    rng = np.random.default_rng(4)
    for ph0 in (torch.tensor(rng.uniform(0.2, 0.8, (1, 6))), torch.ones(1, 6)):
        lin = linear_rest_model(ph0)
        with torch.no_grad():
            exact0 = rest_model(ph0)
        assert torch.allclose(lin(ph0)["rest_vertices"], exact0["rest_vertices"], atol=1e-12)
        ph = (ph0 - 0.01 * torch.tensor(rng.uniform(0, 1, (1, 6)))).requires_grad_()
        near = lin(ph)
        with torch.no_grad():
            exact = rest_model(ph)
        assert (near["rest_vertices"] - exact["rest_vertices"]).norm(dim=-1).max() < 2e-4  # 0.2 mm
        assert (near["rest_bone_poses"] - exact["rest_bone_poses"]).abs().max() < 1e-3
        near["rest_vertices"].square().sum().backward()
        assert torch.isfinite(ph.grad).all() and ph.grad.abs().max() > 0


def test_gradients_finite_on_degenerate_input(anny):
    """A target collapsed to one point (and one full of NaN) gives finite gradients and a finite fit."""
    from meshreg.anny_fit import FitOptions, _Problem, _robust, fit_correspondences
    from meshreg.anny_params import AnnyParams

    prob = _Problem(AnnyParams.neutral(), FitOptions())
    loss = _robust((prob.body() - torch.zeros(3, dtype=torch.float64)).square().sum(-1), 0.03).mean() + prob.prior()
    loss.backward()
    assert all(torch.isfinite(t.grad).all() for t in (prob.u, prob.pose, prob.rot, prob.trans))
    target = np.full((13718, 3), np.nan)
    target[:5000] = 0.1
    p = fit_correspondences(target, opts=FitOptions(iters=(2, 2, 2), alternations=1))
    assert np.isfinite(p.vertices()).all() and ((p.phenotype >= 0) & (p.phenotype <= 1)).all()


def test_fit_recovers_a_generated_mesh(anny):
    """Fitting a mesh Anny generated recovers the mesh, the pose and (roughly) the phenotype."""
    from meshreg import body
    from meshreg.anny_fit import fit_correspondences

    truth, angles = _truth(11, 0.35)
    target = truth.vertices(canonical=True)
    fit = fit_correspondences(target)
    v2v_mm = np.linalg.norm(fit.vertices(canonical=True) - target, axis=1).mean() * 1000
    assert v2v_mm < 8.0, v2v_mm  # measured 2-6 mm on such bodies
    moved = [body.bone_labels().index(b) for b in angles]
    err = _angle_deg(fit.pose[moved], truth.pose[moved])
    assert np.median(err) < 6.0, np.median(err)
    assert np.abs(fit.phenotype - truth.phenotype).mean() < 0.2
    assert _angle_deg(fit.rotation, truth.rotation) < 5.0  # the pelvis tilt trades with the hips and spine


def test_a_phenotype_started_at_its_bound_still_moves(anny):
    """A phenotype started at 0 or 1 (where the Gauss-Newton start clips it) is still fitted: the fit
    optimises u with phenotype = (1 + sin u) / 2, whose gradient in u is 0 at the bounds; before
    ``PHENOTYPE_MARGIN`` such a start stayed at its bound for good."""
    import dataclasses

    from meshreg.anny_fit import fit_correspondences

    truth, _ = _truth(9, 0.0)
    truth.phenotype = np.array([0.5, 0.3, 0.6, 0.4, 0.7, 0.5])
    start = dataclasses.replace(truth, phenotype=np.array([0.5, 0.3, 0.6, 0.4, 0.0, 0.5]))  # height at 0
    fit = fit_correspondences(truth.vertices(canonical=True), init=start)
    assert abs(fit.phenotype[4] - 0.7) < 0.1, fit.phenotype  # measured 0.67 (before: 0.00)
    v2v_mm = np.linalg.norm(fit.vertices(canonical=True) - truth.vertices(canonical=True), axis=1).mean() * 1000
    assert v2v_mm < 3.0, v2v_mm  # measured 0.56 mm


def test_pose_prior_keeps_joints_within_limits(anny):
    """Knees and elbows bent the impossible way in the target stay (nearly) within their limits."""
    from meshreg import body
    from meshreg.anny_fit import fit_correspondences, limit_arrays
    from meshreg.anny_params import AnnyParams

    labels = body.bone_labels()
    impossible = AnnyParams.neutral()
    for bone, axis, deg in (("lowerleg01.L", 0, -40), ("lowerleg01.R", 0, -40), ("lowerarm01.L", 0, 40), ("lowerarm01.R", 0, 40)):
        impossible.pose[labels.index(bone), axis] = np.deg2rad(deg)
    fit = fit_correspondences(impossible.vertices(canonical=True))
    lo, hi = limit_arrays()
    slack = np.deg2rad(4.0)
    limited = np.isfinite(lo)
    assert (fit.pose[limited] >= lo[limited] - slack).all() and (fit.pose[limited] <= hi[limited] + slack).all()
    # the same fit without the prior follows the target out of range
    from meshreg.anny_fit import FitOptions

    free = fit_correspondences(impossible.vertices(canonical=True), opts=FitOptions(limit_weight=0.0))
    assert free.pose[labels.index("lowerleg01.L"), 0] < np.deg2rad(-25)


def _elbows_bent_as_hinges(deg: float):
    """Anny's neutral body with both elbows flexed ``deg`` about their own hinge (beyond the rest bend), and the
    elbows' indices."""
    from meshreg.anny_fit import hinge_limits
    from meshreg.anny_params import AnnyParams

    idx, frames, _, _ = hinge_limits()
    truth = AnnyParams.neutral()
    truth.pose[idx] = np.deg2rad(deg) * frames[:, 0]
    return truth, idx


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_limit_excess_is_the_nearer_box_per_bone(anny, dtype):
    """``limit_excess`` against a per-bone loop: the squared angles outside the box of :mod:`meshreg.poses` (with
    ``freed``, its wider boxes), and for an elbow with ``freed`` those of whichever box (that one or its own) is
    nearer; finite gradients at rest, on a box's edge and where the two boxes tie."""
    from meshreg.anny_fit import hinge_limits, limit_arrays, limit_box, limit_excess

    rng = np.random.default_rng(0)
    lo, hi = limit_arrays()
    idx, frames, h_lo, h_hi = hinge_limits()
    out = lambda x, a, b: np.square(np.maximum(a - x, 0) + np.maximum(x - b, 0))
    for trial in range(5):
        pose = rng.normal(0, 0.8, lo.shape)
        for freed in (False, True):
            got = limit_excess(torch.as_tensor(pose, dtype=dtype), limit_box(dtype, freed)).numpy()
            b_lo, b_hi = limit_arrays(freed)
            want = np.where(np.isfinite(b_lo), out(pose, b_lo, b_hi), 0.0)
            if freed:
                for k, j in enumerate(idx):
                    own = out(frames[k] @ pose[j], h_lo[k], h_hi[k])
                    want[j] = want[j] if want[j].sum() <= own.sum() else own
            np.testing.assert_allclose(got, want, rtol=1e-4 if dtype == torch.float32 else 1e-12, atol=1e-6)
    truth, _ = _elbows_bent_as_hinges(70.0)
    assert limit_excess(torch.as_tensor(truth.pose), limit_box(freed=True))[idx].sum() == 0  # inside its own box
    assert limit_excess(torch.as_tensor(truth.pose))[idx].sum() > np.deg2rad(20) ** 2  # past the other's z
    edge = np.zeros_like(lo)
    edge[idx] = h_hi[:, :1] * frames[:, 0]  # on the own box's edge (flexion)
    tie = np.zeros_like(lo)
    tie[idx] = np.deg2rad(1.0)  # a little out of both
    for pose in (np.zeros_like(lo), edge, tie):
        p = torch.as_tensor(pose, dtype=dtype).requires_grad_()
        limit_excess(p, limit_box(dtype, True)).sum().backward()
        assert torch.isfinite(p.grad).all()


def test_freed_limits_are_wider_where_given_and_mirrored(anny):
    """``limit_arrays(freed=True)``: the boxes of :data:`FREED_LIMITS_DEG` contain those of :mod:`meshreg.poses`,
    differ only on the bones it names, and the right side is the left's mirror (y and z negated and swapped)."""
    from meshreg import body
    from meshreg.anny_fit import FREED_LIMITS_DEG, limit_arrays

    labels = body.bone_labels()
    lo, hi = limit_arrays()
    f_lo, f_hi = limit_arrays(freed=True)
    assert (f_lo <= lo).all() and (f_hi >= hi).all()
    named = [labels.index(b) for b in FREED_LIMITS_DEG] + [labels.index(b[:-2] + ".R") for b in FREED_LIMITS_DEG if b.endswith(".L")]
    other = np.setdiff1d(np.arange(len(labels)), named)
    assert np.array_equal(f_lo[other], lo[other]) and np.array_equal(f_hi[other], hi[other])
    assert ((f_lo[named] < lo[named]) | (f_hi[named] > hi[named])).any(1).all()
    for bone in (b for b in FREED_LIMITS_DEG if b.endswith(".L")):
        left, right = labels.index(bone), labels.index(bone[:-2] + ".R")
        np.testing.assert_array_equal(f_lo[right], [f_lo[left, 0], -f_hi[left, 1], -f_hi[left, 2]])
        np.testing.assert_array_equal(f_hi[right], [f_hi[left, 0], -f_lo[left, 1], -f_lo[left, 2]])


def test_an_elbow_bent_as_a_hinge_is_fitted_in_its_own_box(anny):
    """Elbows flexed 70 degrees about their own hinge (as a human elbow bends; outside the box of
    :mod:`meshreg.poses`, whose z it leaves by 27 degrees) are fitted from their exact correspondences with
    ``freed_limits``; without it the fit stays in the box and misses them (1.9 mm V2V over the whole body)."""
    from meshreg.anny_fit import FitOptions, fit_correspondences

    truth, idx = _elbows_bent_as_hinges(70.0)
    target = truth.vertices(canonical=True)
    v2v_mm = lambda p: np.linalg.norm(p.vertices(canonical=True) - target, axis=1).mean() * 1000
    free = fit_correspondences(target, init=truth, opts=FitOptions(freed_limits=True))
    boxed = fit_correspondences(target, init=truth)
    assert v2v_mm(free) < 0.1 and v2v_mm(boxed) > 1.0, (v2v_mm(free), v2v_mm(boxed))  # measured 0.00 and 1.88


@pytest.mark.parametrize("stance", ["hands_on_hips", "bending"])
def test_an_aimed_stance_is_fitted_in_the_freed_limits(anny, stance):
    """An aimed stance of :mod:`meshreg.poses` whose shoulders (hands on hips: 27 degrees past the box's x) or
    spine (bending) leave the box of :mod:`meshreg.poses` is fitted from its exact correspondences with
    ``freed_limits``; in the box the fit misses it by millimetres (measured 0.00 against 2.83 mm, bending 0.00 against
    3.74)."""
    from meshreg import body
    from meshreg.anny_fit import FitOptions, fit_correspondences
    from meshreg.anny_params import AnnyParams
    from meshreg.poses import stance_angles

    labels = body.bone_labels()
    truth = AnnyParams.neutral()
    for bone, rv in stance_angles(stance, truth.phenotype).items():
        truth.pose[labels.index(bone)] = rv
    target = truth.vertices(canonical=True)
    v2v_mm = lambda p: np.linalg.norm(p.vertices(canonical=True) - target, axis=1).mean() * 1000
    free = fit_correspondences(target, init=truth, opts=FitOptions(freed_limits=True))
    boxed = fit_correspondences(target, init=truth)
    assert v2v_mm(free) < 0.5 and v2v_mm(boxed) > 2.0, (v2v_mm(free), v2v_mm(boxed))


def test_repose_keeps_the_fitted_shape(anny):
    """Re-posing changes the pose only: bone lengths and the rest shape stay."""
    from meshreg import body

    truth, _ = _truth(5, 0.6)
    parents = body.anny_model().bone_parents
    for target in ("tpose", "rest"):
        new = truth.reposed(target)
        a, b = truth.joints(canonical=True), new.joints(canonical=True)
        la = np.linalg.norm(a[1:] - a[parents[1:]], axis=1)
        lb = np.linalg.norm(b[1:] - b[parents[1:]], axis=1)
        assert np.abs(la - lb).max() < 1e-9
        assert np.array_equal(new.phenotype, truth.phenotype)
    tp = truth.reposed("tpose").joints(canonical=True)
    labels = body.bone_labels()
    for side in (".L", ".R"):  # the T-pose's upper arms are horizontal in the body's frame
        d = tp[labels.index("lowerarm01" + side)] - tp[labels.index("upperarm01" + side)]
        assert abs(np.degrees(np.arcsin(d[2] / np.linalg.norm(d)))) < 1.0
    with pytest.raises(MeshregError):
        truth.reposed("moonwalk")


def test_offsets_reproduce_target_and_move_with_the_body(anny):
    """Anny+D: offsets fitted to a smoothly inflated body reproduce it, and re-pose with it."""
    import dataclasses

    from meshreg import body, geometry
    from meshreg.anny_fit import fit_offsets

    truth, _ = _truth(7, 0.35)
    rest_n = geometry.vertex_normals(truth.rest_vertices(), body.faces())
    inflated = dataclasses.replace(truth, offsets=0.015 * rest_n)  # 1.5 cm "clothing"
    target = inflated.vertices(canonical=True)
    fit = fit_offsets(truth, target, smooth=1.0)
    err = np.linalg.norm(fit.vertices(canonical=True) - target, axis=1) * 1000
    assert np.median(err) < 1.5 and err.mean() < 3.0, (np.median(err), err.mean())
    moved = np.linalg.norm(fit.reposed("tpose").vertices(canonical=True) - inflated.reposed("tpose").vertices(canonical=True), axis=1)
    assert np.median(moved) * 1000 < 2.0


def test_params_file_round_trip_and_refusals(anny, tmp_path):
    from meshreg.anny_params import load_params, save_params

    truth, _ = _truth(3)
    truth.frame = {"scale": 0.001, "rotation": np.eye(3).tolist(), "units": "mm", "up": "z"}
    save_params(truth, tmp_path / "p.json")
    back = load_params(tmp_path / "p.json")
    assert np.abs(back.vertices() - truth.vertices()).max() < 1e-2  # mm, after rounding to 1e-6 rad
    d = json.loads((tmp_path / "p.json").read_text())
    bad = {"not json": "{", "a list": "[1, 2]", "wrong format": json.dumps({**d, "format": "smplx"}),
           "phenotype out of range": json.dumps({**d, "phenotype": {**d["phenotype"], "age": 3.0}}),
           "NaN pose": json.dumps({**d, "pose_local_ref_rotvec": {"root": [float("nan"), 0, 0]}}),
           "unknown bone": json.dumps({**d, "pose_local_ref_rotvec": {"tail": [0, 0, 0]}}),
           "missing key": json.dumps({k: v for k, v in d.items() if k != "translation_m"})}
    for name, text in bad.items():
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(MeshregError):
            load_params(tmp_path / "bad.json")


def _cli(*args):
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    return subprocess.run([sys.executable, "-m", "meshreg.cli", *args], capture_output=True, text=True, env=env)


def test_cli_fit_and_repose(anny, tmp_path):
    """A registration in mm (Anny's topology) -> fit -> params + mesh in mm -> repose."""
    from meshreg import body
    from meshreg.scan import load_scan, save_scan

    truth, _ = _truth(21, 0.35)
    reg = tmp_path / "reg.ply"
    save_scan(reg, truth.vertices(canonical=True) * 1000.0, faces=body.faces())
    before = reg.read_bytes()
    r = _cli("fit", str(reg), "-o", str(tmp_path / "p.json"), "--camera-eye", "0,-2000,900", "-q")  # a camera eye is a raw scan's
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "camera eye" in r.stderr, r.stderr
    assert not (tmp_path / "p.json").exists()
    r = _cli("fit", str(reg), "-o", str(tmp_path / "p.json"), "--mesh", str(tmp_path / "fit.ply"), "-q")
    assert r.returncode == 0, r.stderr
    assert reg.read_bytes() == before
    fit = load_scan(tmp_path / "fit.ply").points
    assert np.linalg.norm(fit - truth.vertices(canonical=True) * 1000, axis=1).mean() < 8.0  # mm, the input's units
    info = json.loads((tmp_path / "p.json").read_text())["info"]
    assert info["input"] == "registration" and info["units"] == "mm"
    assert 0.5 < info["measurements"]["height_m"] < 2.3
    r = _cli("repose", str(tmp_path / "p.json"), "--pose", "tpose", "-o", str(tmp_path / "t.obj"))
    assert r.returncode == 0, r.stderr
    t = load_scan(tmp_path / "t.obj").points
    assert t.shape == (13718, 3) and np.ptp(t, axis=0).max() > 500  # still millimetres
    r = _cli("repose", str(tmp_path / "p.json"), "--pose", str(tmp_path / "p.json"), "-o", str(tmp_path / "same.ply"))
    assert r.returncode == 0, r.stderr
    assert np.abs(load_scan(tmp_path / "same.ply").points - fit).max() < 0.05


def test_cli_fit_raw_scan(anny, tmp_path):
    """A raw scan is registered first, then fitted; the fitted body is close to the truth."""
    from meshreg.synth import SynthOptions, body_case, write_case

    case = body_case(4, SynthOptions(kind="points", n_points=30_000, wideness=0.2))
    paths = write_case(case, tmp_path / "case")
    r = _cli("fit", paths["scan"], "-o", str(tmp_path / "p.json"), "--mesh", str(tmp_path / "fit.npy"), "--offsets",
             "--png", str(tmp_path / "fit.png"), "-q")
    assert r.returncode == 0, r.stderr
    fit = np.load(tmp_path / "fit.npy")
    assert np.linalg.norm(fit - case.gt, axis=1).mean() * 1000 < 30.0
    info = json.loads((tmp_path / "p.json").read_text())["info"]
    assert info["input"] == "scan" and {"register", "fit", "scan_refinement", "offsets"} <= set(info["timings_s"])
    assert (tmp_path / "fit.png").stat().st_size > 10_000


@pytest.mark.parametrize("args, message", [
    (["fit", "{missing}", "-o", "{tmp}/p.json"], "no such file"),
    (["fit", "{garbage}", "-o", "{tmp}/p.json"], ""),
    (["fit", "{garbage}", "-o", "{tmp}/p.txt"], ".json"),
    (["fit", "{garbage}", "-o", "{tmp}/p.json", "--mesh", "{tmp}/m.xyz"], "mesh output"),
    (["repose", "{garbage}", "--pose", "tpose", "-o", "{tmp}/o.ply"], "parameter file"),
    (["repose", "{params}", "--pose", "moonwalk", "-o", "{tmp}/o.ply"], "no such file"),
    (["repose", "{params}", "--pose", "tpose", "-o", "{params}"], "is the input"),
])
def test_cli_fit_refusals(anny, tmp_path, args, message):
    """Bad input: exit 2, one line, nothing written."""
    from meshreg.anny_params import AnnyParams, save_params

    garbage = tmp_path / "garbage.json"
    garbage.write_bytes(os.urandom(300))
    params = tmp_path / "params.json"
    save_params(AnnyParams.neutral(), params)
    fill = {"missing": str(tmp_path / "nope.ply"), "garbage": str(garbage), "tmp": str(tmp_path), "params": str(params)}
    before = set(tmp_path.iterdir())
    r = _cli(*[a.format(**fill) for a in args])
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert len(r.stderr.strip().splitlines()) == 1 and message in r.stderr, r.stderr
    assert set(tmp_path.iterdir()) == before


def test_normal_compatible_matching_matches_brute_force(rng):
    """anny_fit._compatible: the nearest point whose normal agrees, against a brute-force search
    (within the k nearest; inf where none of them agrees)."""
    from scipy.spatial import cKDTree

    from meshreg.anny_fit import _compatible

    pts = rng.normal(size=(400, 3))
    nrm = rng.normal(size=(400, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    q = rng.normal(size=(50, 3))
    qn = rng.normal(size=(50, 3))
    qn /= np.linalg.norm(qn, axis=1, keepdims=True)
    dist, idx = _compatible(cKDTree(pts), q, qn, nrm, k=8)
    for i in range(len(q)):
        d = np.linalg.norm(pts - q[i], axis=1)
        near8 = np.argsort(d)[:8]
        ok = [j for j in near8 if nrm[j] @ qn[i] > 0]
        if ok:
            assert idx[i] == ok[0] and np.isclose(dist[i], d[ok[0]])
        else:
            assert np.isinf(dist[i])


def test_a_bone_the_scan_misses_relaxes_toward_rest(anny):
    """Scan refinement (``scan_unseen_rest``): a forearm and hand cut from the scan, started bent 70
    degrees, straighten toward rest, while the bones the scan sees stay fitted; without the pull the
    forearm stays bent (nothing in the scan moves it). ``_Support`` counts the matched share."""
    import dataclasses

    from meshreg import body
    from meshreg.anny_fit import FitOptions, _Support, fit_vertices, refine_to_scan
    from meshreg.anny_params import AnnyParams
    from meshreg.methods.hybrid import descendants
    from meshreg.skinning import body_weights

    labels = body.bone_labels()
    elbow = labels.index("lowerarm01.L")
    truth = AnnyParams.neutral()
    from scipy.spatial import cKDTree

    v = truth.vertices(canonical=True)
    fore = body_weights()[:, descendants("lowerarm01.L")].sum(1) > 0.05  # the forearm and the hand
    cut = cKDTree(v[fore]).query(v)[0] < 0.06  # ... and what lies within 6 cm of them (the elbow's surroundings)
    points = v[~cut]
    start = dataclasses.replace(truth, pose=truth.pose.copy())
    start.pose[elbow] = np.deg2rad([-70.0, 0.0, 0.0])  # within its limits (flexion about -x)
    opts = FitOptions(scan_rounds=3, vertex_subset=3000, scan_unseen_rest=1e-3)
    pulled = refine_to_scan(start, points, opts=opts)
    free = refine_to_scan(start, points, opts=dataclasses.replace(opts, scan_unseen_rest=0.0))
    bend = lambda p: float(np.degrees(np.linalg.norm(p.pose[elbow])))
    assert bend(pulled) < 35.0 and bend(free) > 60.0, (bend(pulled), bend(free))  # measured 0.2 and 70.0
    seen = ~cut
    err = lambda p: np.linalg.norm(p.vertices(canonical=True)[seen] - points, axis=1).mean() * 1000
    assert err(pulled) < 5.0, err(pulled)

    sub = fit_vertices(3000)
    full, part = _Support(None), _Support(sub)
    n = len(cut)
    assert np.all(full.unseen(np.ones(n, bool)) == 0) and part.unseen(np.ones(len(sub), bool)).max() == 0
    none = full.unseen(np.zeros(n, bool))
    assert none[0] == 0 and np.all(none[1:][full.mass[1:] > 0] == 1)
    u = full.unseen(~cut)  # the forearm's bones see nothing; the spine sees nearly all of itself
    assert u[elbow] == 1 and u[labels.index("spine01")] == 0
    assert np.allclose(part.unseen(~cut[sub])[[elbow, labels.index("spine01")]], [1, 0])


def test_a_limb_beyond_the_scans_border_is_not_pulled_onto_its_rim(anny):
    """Scan refinement (``scan_drop_border``): the scan cut across the left forearm, the body started at
    the truth. Without the rule the vertices beyond the cut are matched to the cut's rim and drag the
    hand back toward it; with it only the vertices within ``BORDER_MARGIN`` of the rim stay matched, and
    the hand stays where it was. ``border_outward`` points out of the surface at a border."""
    import dataclasses

    from meshreg import body, geometry
    from meshreg.anny_fit import FitOptions, refine_to_scan
    from meshreg.anny_params import AnnyParams
    from meshreg.prepare import target_from_points

    truth = AnnyParams.neutral()
    v = truth.vertices(canonical=True)
    f = body.faces()
    pts, fid, _ = geometry.sample_surface(v, f, 30_000, np.random.default_rng(0))
    normals = geometry.face_normals(v, f)[fid]
    hand = body.vertex_parts() == body.PART_NAMES.index("hands")
    left = v[:, 0] > 0
    wrist_x = v[hand & left, 0].min()
    cut_x = wrist_x - 0.08  # 8 cm of the forearm and the whole left hand are beyond the cut
    keep = pts[:, 0] < cut_x
    pts, normals = pts[keep], normals[keep]
    target = target_from_points(pts, normals)  # its border and outward directions, as prepare_target's
    border = target.border
    rim = np.flatnonzero(border & (pts[:, 0] > cut_x - 0.02))
    assert len(rim) > 10
    out = geometry.border_outward(pts, normals, rim)
    assert np.median(out[:, 0]) > 0.8  # out of the surface at the cut: along +x
    np.testing.assert_array_equal(target.outward[rim], out)
    assert not target.outward[~border].any()

    from meshreg.methods.hybrid import FULL_SCAN_REFINEMENT

    full = {**FULL_SCAN_REFINEMENT, "scan_rounds": 6, "scan_unseen_rest": 0.0, "scan_drop_border": True}
    opts = FitOptions(vertex_subset=3000, **full)  # the full scans' refinement, shorter
    kept = refine_to_scan(truth, pts, opts=opts, normals=normals, border=border, outward=target.outward)
    inline = refine_to_scan(truth, pts, opts=opts, normals=normals, border=border)  # outward found there
    np.testing.assert_array_equal(kept.pose, inline.pose)
    pulled = refine_to_scan(truth, pts, opts=dataclasses.replace(opts, scan_drop_border=False), normals=normals, border=border)
    err = lambda p: np.linalg.norm(p.vertices(canonical=True)[hand & left] - v[hand & left], axis=1).mean() * 1000
    assert err(kept) < 15.0 and err(pulled) > 2.5 * err(kept), (err(kept), err(pulled))  # measured 10.9 and 40.7
