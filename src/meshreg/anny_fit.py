"""Fit Anny's pose and phenotype (and optional per-vertex offsets) to a registration or a scan.

A registration gives dense correspondences: vertex i of the target is Anny's vertex i. The fit
minimises a robust (Cauchy) distance between Anny's posed vertices and the target's, weighted
by the registration's confidence, in three stages, each by L-BFGS through Anny's
differentiable model (~9 ms per evaluation with the gradient on this CPU, ~6 ms on a
3,000-vertex subset; :mod:`meshreg.kinematics`, :func:`meshreg.anny_params.rest_model`):

1. global: placement, then phenotype (Gauss-Newton) and pose (per-bone Procrustes), alternated;
2. limbs: + the spine, neck, head, arms and legs (the bones with joint limits);
3. everything: + hands, feet, toes and the rest, with a weak pull toward rest.

The pose prior is a squared hinge outside the joint limits of :mod:`meshreg.poses` (with ``FitOptions.freed_limits``
the shoulders', spine's and hips' outside wider boxes, :data:`FREED_LIMITS_DEG`, and an elbow's outside the nearer of
its box and one about its own hinge, :data:`HINGE_LIMITS_DEG`); the
phenotype is bounded by construction (``0.5 + 0.5 sin u``, each fit starting ``PHENOTYPE_MARGIN``
inside the bounds, where the gradient in u is not 0) with a weak pull toward the mean.
A raw scan is registered first; the fit is then refined on the scan's surface (ICP rounds on
the parametric body). "Anny+D" offsets are solved last, in closed form (a sparse Laplacian-
smoothed least squares), in the rest space so they re-pose with the body.
"""
from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from meshreg.anny_params import AnnyParams, forward
from meshreg.errors import Deadline
from meshreg.lbfgs import LBFGS


@dataclasses.dataclass
class FitOptions:
    """iters: L-BFGS iterations per stage; sigma: robust scale (m); limit_weight: squared-hinge
    weight outside the joint limits (per rad^2); rest_weight: pull toward rest of the bones without
    limits; phenotype_prior: pull toward the mean phenotype; scan_rounds: ICP rounds on a scan;
    offset_smooth: Laplacian weight of the Anny+D offsets; scan_plane_both, scan_sigma_start,
    scan_reach_start, scan_anneal: the scan refinement's matching (:func:`refine_to_scan`)."""

    iters: tuple = (15, 40, 200)
    alternations: int = 2
    sigma: float = 0.03
    limit_weight: float = 0.05
    rest_weight: float = 2e-4
    phenotype_prior: float = 2e-5
    scan_rounds: int = 12
    scan_iters: int = 15
    scan_corr_weight: float = 0.1
    scan_corr_rounds: float = 3  # rounds over which the pull toward the correspondences fades out
    scan_shape_every: int = 1  # the phenotype moves in every n-th round (the others reuse its rest model)
    offset_smooth: float = 4.0
    scan_normal_match: bool = False  # scan refinement: match only points whose normals agree (the hybrid: single views)
    linear_rest: bool = False  # linearised rest model while the phenotype moves: faster, mixed accuracy (BENCHMARKS)
    vertex_subset: int = 0  # > 0: the losses see this many vertices (a fixed random subset), not all: faster
    scan_plane_both: bool = False  # scan refinement: scan points to body vertices point to plane too (the hybrid: full scans)
    scan_sigma_start: float = 0.0  # > sigma: the refinement's robust scale starts here (m), x scan_anneal a round, down to sigma
    scan_reach_start: float = 0.0  # > SCAN_REACH: its body -> scan matching radius starts here (m), x scan_anneal a round
    scan_anneal: float = 0.8
    scan_precondition: bool = False  # scan refinement: L-BFGS on variables scaled by _Problem.scales (the hybrid: on)
    scan_keep_curvature: bool = False  # scan refinement: L-BFGS keeps its curvature pairs from round to round (the hybrid: full scans)
    scan_unseen_rest: float = 0.0  # scan refinement: pull toward rest (per rad^2) of the bones whose vertices the scan barely matches
    scan_drop_border: bool = False  # scan refinement: a body vertex beyond the scan's border (a cut, a hole's rim) is not matched to it
    freed_limits: bool = False  # wider joint limits (FREED_LIMITS_DEG), the elbows also within a box about their own hinge (HINGE_LIMITS_DEG); the hybrid: its last refinement

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def bone_groups() -> dict:
    """Bone indices: 'limbs' (with joint limits) and 'rest' (the others, root excluded)."""
    from meshreg import body
    from meshreg.poses import mirrored_limits

    labels = body.bone_labels()
    limited = [labels.index(b) for b in mirrored_limits() if b in labels]
    others = [i for i in range(1, len(labels)) if i not in limited]
    return {"limbs": np.array(sorted(limited)), "rest": np.array(others)}


def limit_arrays(freed: bool = False):
    """(J, 3) lower and upper limits in radians (+-inf where a bone has none); with ``freed``, the wider boxes of
    :data:`FREED_LIMITS_DEG` where it has them."""
    from meshreg import body
    from meshreg.poses import mirrored_limits

    labels = body.bone_labels()
    lo = np.full((len(labels), 3), -np.inf)
    hi = np.full((len(labels), 3), np.inf)
    for b, lims in mirrored_limits(FREED_LIMITS_DEG if freed else None).items():
        if b in labels:
            i = labels.index(b)
            lo[i], hi[i] = np.deg2rad([l[0] for l in lims]), np.deg2rad([l[1] for l in lims])
    return lo, hi


# The elbow's second box of limits, about its own axes at rest, degrees: flexion about its hinge (0: Anny's rest
# bend of ~42 degrees; -42 straight), twist about the forearm, sideways about their normal (the rows of
# :func:`hinge_limits`' frames). With ``FitOptions.freed_limits`` a pose is penalised by the nearer of its two boxes.
# The box of :mod:`meshreg.poses` (which the pose sampler draws from) is about Anny's x axis, 48 degrees from the bent
# rest elbow's hinge: in it an elbow can neither straighten nor flex as a human one does past ~30 degrees (its z
# leaves +-20). Measured on four aimed stances (:data:`meshreg.poses.AIMED_STANCES`), Anny fitted to the exact
# correspondences from the truth: 4.0-5.4 mm V2V in that box alone, 1.3-4.1 with both (BENCHMARKS "Session 43").
HINGE_LIMITS_DEG = {"lowerarm01": ((-45, 110), (-30, 30), (-10, 10))}
# With ``FitOptions.freed_limits``, wider boxes (degrees, as :data:`meshreg.poses.JOINT_LIMITS_DEG`: the left side and
# the centre) for the shoulders, the spine and the hips. The box of :mod:`meshreg.poses` keeps the eight aimed stances'
# shoulders 15-30 degrees short (arms crossed, hands on hips or behind the head, reaching up), their bent spine and a
# lunge's trailing hip: Anny fitted to the exact correspondences from the truth, 1.3-4.3 mm V2V with the elbows'
# second box alone, 0.2-0.6 with these too (BENCHMARKS "Session 44").
FREED_LIMITS_DEG = {
    "upperarm01.L": ((-155, 75), (-135, 60), (-85, 85)),
    "spine01": ((-28, 35), (-8, 8), (-10, 10)),
    "spine02": ((-28, 35), (-8, 8), (-10, 10)),
    "spine03": ((-28, 35), (-8, 8), (-10, 10)),
    "spine04": ((-25, 30), (-5, 5), (-8, 8)),
    "upperleg01.L": ((-90, 45), (-40, 10), (-30, 30)),
}


def hinge_limits():
    """The elbows' second box (:data:`HINGE_LIMITS_DEG`): (B,) bone indices, (B, 3, 3) their frames (rows:
    :func:`meshreg.poses.hinge_axis`, the forearm's direction made normal to it, their cross product) on the mean
    phenotype's rest skeleton, each side from its own, and (B, 3) lower and (B, 3) upper limits (radians), the same
    on both sides (the frames mirror). Empty arrays when the dict is empty."""
    return _hinge_limits(tuple(HINGE_LIMITS_DEG.items()))


@functools.lru_cache(maxsize=4)
def _hinge_limits(items: tuple):
    from meshreg import body
    from meshreg.anny_params import rest_model
    from meshreg.poses import AIM_END, hinge_axis

    labels = body.bone_labels()
    with torch.no_grad():
        heads = rest_model(torch.full((1, 6), 0.5, dtype=torch.float64))["rest_bone_poses"][0, :, :3, 3].numpy()
    idx, frames, lo, hi = [], [], [], []
    for bone, lims in items:
        upper = next(b for b, e in AIM_END.items() if e == bone)
        for side in ("L", "R"):
            at = lambda b: heads[labels.index(f"{b}.{side}")]
            e1 = hinge_axis(f"{bone}.{side}", at(bone) - at(upper))
            e2 = at(AIM_END[bone]) - at(bone)
            e2 = e2 - (e2 @ e1) * e1
            e2 /= np.linalg.norm(e2)
            idx.append(labels.index(f"{bone}.{side}"))
            frames.append(np.stack([e1, e2, np.cross(e1, e2)]))
            lo.append(np.deg2rad([l[0] for l in lims]))
            hi.append(np.deg2rad([l[1] for l in lims]))
    return (np.array(idx, dtype=np.int64), np.array(frames).reshape(-1, 3, 3), np.array(lo).reshape(-1, 3),
            np.array(hi).reshape(-1, 3))


def limit_box(dtype=torch.float64, freed: bool = False) -> tuple:
    """The joint limits as tensors for :func:`limit_excess`: (J, 3) lower and upper bounds (+-1e9 where a bone has
    none; with ``freed``, :func:`limit_arrays`' wider boxes), then, with ``freed``, the elbows' second box
    (:func:`hinge_limits`: (B,) indices, (B, 3, 3) frames, (B, 3) lower and upper bounds; without it, B = 0)."""
    lo, hi = limit_arrays(freed)
    idx, frames, h_lo, h_hi = hinge_limits() if freed else _hinge_limits(())
    t = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=dtype)
    return (t(np.where(np.isfinite(lo), lo, -1e9)), t(np.where(np.isfinite(hi), hi, 1e9)), torch.as_tensor(idx), t(frames),
            t(h_lo), t(h_hi))


def limit_excess(pose: torch.Tensor, box: tuple | None = None) -> torch.Tensor:
    """(J, 3) the squared angles (rad^2) by which rotation vectors (J, 3) lie outside their joint limits, per axis (0
    for a bone without limits); an elbow in ``box``'s second box is measured on the axes of whichever of its two boxes
    is nearer. ``box``: :func:`limit_box` of the pose's dtype (made, without the second box, when None). The fit's
    pose prior is ``limit_weight`` times its sum, the root excluded."""
    lo, hi, idx, frames, h_lo, h_hi = limit_box(pose.dtype) if box is None else box
    excess = (torch.relu(lo - pose) + torch.relu(pose - hi)).square()
    if len(idx):  # the elbows: the nearer of the two boxes
        own = torch.einsum("bij,bj->bi", frames, pose[idx])
        other = (torch.relu(h_lo - own) + torch.relu(own - h_hi)).square()
        nearer = excess[idx].sum(-1, keepdim=True) <= other.sum(-1, keepdim=True)
        excess = excess.index_put((idx,), torch.where(nearer, excess[idx], other))
    return excess


PHENOTYPE_MARGIN = 0.02  # a phenotype is optimised from at least this far inside [0, 1] (see phenotype_angles)


def phenotype_angles(phenotype: np.ndarray) -> np.ndarray:
    """(6,) the angles u that the fit optimises, phenotype = (1 + sin u) / 2, from phenotypes (6,) in
    [0, 1] moved ``PHENOTYPE_MARGIN`` inside it: at 0 or 1 exactly the gradient in u is 0, and a
    phenotype that the Gauss-Newton start clipped there could never move again (measured: a tall
    toddler fitted at height 0.00, 14.4 mm from the truth; restarted at the mean phenotype, 1.4 mm)."""
    inside = np.clip(np.asarray(phenotype, np.float64), PHENOTYPE_MARGIN, 1.0 - PHENOTYPE_MARGIN)
    return np.arcsin(2.0 * inside - 1.0)


class _Problem:
    """The parameters being optimised and the prior terms; ``body()`` gives (V, 3) vertices."""

    def __init__(self, params: AnnyParams, opts: FitOptions, vertices: np.ndarray | None = None):
        self.opts = opts
        self.sub = vertices  # (K,) the vertex indices body() computes, None: all
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64))
        self.u = t(phenotype_angles(params.phenotype)).requires_grad_()
        self.pose = t(params.pose).clone().requires_grad_()
        self.rot = t(params.rotation).clone().requires_grad_()
        self.trans = t(params.translation).clone().requires_grad_()
        self.full_offsets = None if params.offsets is None else np.array(params.offsets, np.float64)  # held, not fitted
        self.offsets = None if params.offsets is None else t(params.offsets if vertices is None else params.offsets[vertices])
        self.box = limit_box(freed=opts.freed_limits)
        groups = bone_groups()
        self.rest_mask = torch.zeros(len(self.pose), 1, dtype=torch.float64)
        self.rest_mask[groups["rest"]] = 1.0
        self.groups = groups
        self.frame, self.info = params.frame, dict(params.info)
        self._kept = None  # (key, leaves, L-BFGS) of the last run with keep (run)

    def forget(self):
        """The next :meth:`run` starts L-BFGS afresh (its objective changed in form)."""
        self._kept = None

    def phenotype(self):
        return 0.5 + 0.5 * torch.sin(self.u)

    def body(self, rest=None):
        """(V, 3) the posed body, or (K, 3) its subset's vertices."""
        off = None if self.offsets is None else self.offsets[None]
        return forward(self.phenotype()[None], self.pose[None], self.rot[None], self.trans[None], off, rest, self.sub)[0]

    def joints(self, rest=None):
        """(J, 3) the posed bone heads."""
        from meshreg.anny_params import posed_joints

        return posed_joints(self.phenotype()[None], self.pose[None], self.rot[None], self.trans[None], rest)[0]

    def prior(self):
        o = self.opts
        limits = o.limit_weight * limit_excess(self.pose, self.box)[1:].sum()
        rest = o.rest_weight * (self.rest_mask * self.pose.square()).sum()
        pheno = o.phenotype_prior * (self.phenotype() - 0.5).square().sum()
        return limits + rest + pheno

    def params(self, info=None) -> AnnyParams:
        pose = self.pose.detach().numpy().copy()
        pose[0] = 0.0
        return AnnyParams(self.phenotype().detach().numpy().copy(), pose, self.rot.detach().numpy().copy(),
                          self.trans.detach().numpy().copy(), self.full_offsets, self.frame, {**self.info, **(info or {})})

    def scales(self) -> dict:
        """Per variable name, the step (a tensor broadcasting to the variable) that moves the body by
        about a metre mean over its vertices: ``(D + PRECONDITION_FLOOR)^-1/2``, D the Gauss-Newton
        diagonal of the mean squared distance over all vertices. D is 1 for the translation; for a
        rotation, the mean squared lever arm times 2/3 (a random axis), the pose's weighted by the
        skinning mass of the bone and every bone below it; for the phenotype, from its rest vertices'
        Jacobian (the pose turns, and barely stretches, what it changes). ~20 ms."""
        from meshreg.anny_params import rest_jacobian

        with torch.no_grad():
            ph = self.phenotype()
            rest_v, rest_p, jac, _ = rest_jacobian(ph[None])  # jac: (6, V, 3)
            d_u = jac.square().sum(-1).mean(1) * (0.5 * torch.cos(self.u)).square()
            rest = {"rest_vertices": rest_v, "rest_bone_poses": rest_p}
            v = forward(ph[None], self.pose[None], self.rot[None], self.trans[None], None, rest)[0].numpy()
            heads = self.joints(rest).numpy()
        vi, bi, w = _down_pairs()
        d_pose = np.bincount(bi, w * w * np.square(v[vi] - heads[bi]).sum(1), minlength=len(heads)) / len(v) * (2.0 / 3.0)
        d_rot = float(np.square(v - self.trans.detach().numpy()).sum(1).mean()) * (2.0 / 3.0)
        inv = lambda d: torch.as_tensor(1.0 / np.sqrt(np.asarray(d, np.float64) + PRECONDITION_FLOOR))
        return {"pose": inv(d_pose)[:, None], "rot": inv(d_rot), "trans": torch.ones((), dtype=torch.float64), "u": inv(d_u.numpy())}

    def run(self, loss_fn, variables, bones, iters, of=None, scales=None, keep=False):
        """L-BFGS on ``variables`` (names), the pose restricted to ``bones`` (indices), of ``loss_fn``
        applied to ``of(rest)`` (default :meth:`body`); returns the last loss. ``scales``: of
        :meth:`scales`: L-BFGS then runs on the variables divided by them (preconditioned: its first
        steps, with no curvature learnt yet, move every part of the body alike). ``keep``: go on from
        the L-BFGS state of the last run with ``keep`` on the same variables, bones, scales and
        iterations (its curvature pairs: the next ICP round's objective, matched anew, is nearly the
        same), unless :meth:`forget` was called since; no pair is formed across the two objectives."""
        mask = torch.zeros(self.pose.shape[0], 1, dtype=torch.float64)
        if bones is not None and len(bones):
            mask[bones] = 1.0
        scale = {k: x for k, x in (scales or {}).items() if k in variables}
        key = (tuple(variables), id(scales), None if bones is None else np.asarray(bones).tobytes(), iters)
        kept = self._kept if keep and self._kept is not None and self._kept[0] == key else None
        if kept is not None:
            _, leaves, opt = kept
            with torch.no_grad():
                for k in variables:  # the variables as they stand (the leaves L-BFGS holds are reused)
                    leaves[k].copy_(getattr(self, k).detach() / scale[k] if k in scale else getattr(self, k).detach())
            if "d" in opt.state:  # a zero last step: the first iteration forms no curvature pair across the change
                opt.state["d"] = torch.zeros_like(opt.state["d"])
        else:
            leaves = {k: (getattr(self, k).detach() / scale[k]).requires_grad_() if k in scale else getattr(self, k) for k in variables}
            opt = LBFGS([leaves[k] for k in variables], lr=1.0, max_iter=iters, history_size=20,
                        tolerance_grad=1e-10, tolerance_change=1e-13)  # strong-Wolfe line search
        self._kept = (key, leaves, opt) if keep else None
        rest, linear = None, None
        if "u" not in variables:  # the phenotype is held: its rest model once
            from meshreg.anny_params import rest_model

            with torch.no_grad():
                rest = rest_model(self.phenotype()[None], self.sub)
        elif self.opts.linear_rest:  # it moves: a linearisation at the start (the reported body is exact)
            from meshreg.anny_params import linear_rest_model

            linear = linear_rest_model(self.phenotype()[None])
            if self.sub is not None:
                full, sub = linear, torch.as_tensor(self.sub)
                linear = lambda ph: (lambda r: {**r, "rest_vertices": r["rest_vertices"][:, sub]})(full(ph))
        last = [np.inf]

        def closure():
            opt.zero_grad()
            for k in scale:  # the variables the losses read, from L-BFGS's scaled ones
                setattr(self, k, leaves[k] * scale[k])
            loss = loss_fn((of or self.body)(rest if linear is None else linear(self.phenotype()[None]))) + self.prior()
            loss.backward()
            if "pose" in leaves and leaves["pose"].grad is not None:
                leaves["pose"].grad.mul_(mask)
            last[0] = float(loss.detach())
            return loss

        opt.step(closure)
        for k in scale:
            setattr(self, k, (leaves[k] * scale[k]).detach().requires_grad_())
        return last[0]


PRECONDITION_FLOOR = 0.03  # m^2, added to each Gauss-Newton diagonal of _Problem.scales (a step at most ~6x the translation's)


@functools.lru_cache(maxsize=1)
def _down_pairs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each vertex's skinning weight on each bone and every bone below it, where above 1e-4:
    (vertex indices (P,), bone indices (P,), weights (P,)), ~150k pairs."""
    from meshreg.anny_data import anny_data

    down = _bone_weights().copy()  # (V, J)
    parents = list(anny_data().bone_parents)
    for j in range(len(parents) - 1, 0, -1):  # parents come before their children: sum upward
        if parents[j] >= 0:
            down[:, parents[j]] += down[:, j]
    vi, bi = np.nonzero(down > 1e-4)
    return vi, bi, down[vi, bi]


def _plane_r2(diff, normals):
    """Squared point-to-plane distance of offsets (P, 3) along unit normals (P, 3), plus a tenth of
    the squared point-to-point one (so a pair cannot slide without limit)."""
    return (diff * normals).sum(-1).square() + 0.1 * diff.square().sum(-1)


def _robust(r2, sigma):
    """Cauchy: sigma^2 log(1 + r^2 / sigma^2), ~r^2 for small residuals."""
    return sigma**2 * torch.log1p(r2 / sigma**2)


AGES, HEIGHTS = (0.1, 0.35, 0.65, 1.0), (0.0, 0.5, 1.0)


def initial_params(target: np.ndarray, weights: np.ndarray, frame: dict | None = None) -> AnnyParams:
    """The best start over an (age, height) grid: each candidate placed by a rigid Procrustes of
    its hips and posed by :func:`procrustes_pose`, scored by the robust mean distance."""
    from meshreg.anny_params import rest_bodies

    grid = np.array([[0.5, a, 0.5, 0.5, h, 0.5] for a in AGES for h in HEIGHTS])
    rest_all = rest_bodies(grid)
    best = None
    for ph, rest in zip(grid, rest_all):
        params = _place(AnnyParams.neutral(), rest, target, weights)
        params.phenotype = ph
        params.pose = procrustes_pose(params, target, weights)
        d2 = np.square(params.vertices(canonical=True) - target).sum(1)
        score = float((weights * np.log1p(d2 / 0.03**2)).sum())
        if best is None or score < best[0]:
            best = (score, params)
    params = best[1]
    if frame is not None:
        params.frame = frame
    return params


def _place(params: AnnyParams, rest: np.ndarray, target: np.ndarray, weights: np.ndarray) -> AnnyParams:
    """Placement from a rigid Procrustes of the rest body's (V, 3) hips (the bones no pose moves
    relative to the root) onto the target's."""
    from meshreg import body
    from meshreg.align import umeyama
    from meshreg.rotations import rotmat_to_rotvec

    labels = body.bone_labels()
    hips = [labels.index(b) for b in ("root", "pelvis.L", "pelvis.R", "spine05") if b in labels]
    core = (_bone_weights()[:, hips].sum(1) > 0.5) & (weights > 0.05)
    if core.sum() < 20:
        core = weights > 0.05
    sim = umeyama(rest[core], target[core], weights[core], with_scale=False)
    params.rotation = rotmat_to_rotvec(torch.as_tensor(sim.rotation)).numpy()
    params.translation = np.asarray(sim.translation, np.float64)
    params.pose = np.zeros_like(params.pose)
    return params


def procrustes_pose(params: AnnyParams, target: np.ndarray, weights: np.ndarray, min_weight: float = 15.0) -> np.ndarray:
    """(J, 3) local-ref pose from per-bone rigid Procrustes down the kinematic tree (~40 ms).

    Each bone's rotation about its posed head (placed by its parent) is the weighted Kabsch
    fit of its skinned vertices' rest positions to the target's; bones with under 3 vertices'
    worth of weight keep their parent's rotation. The placement and phenotype are kept.
    """
    from meshreg.anny_data import anny_data
    from meshreg.anny_params import rest_model
    from meshreg.kinematics import local_ref_rotations
    from meshreg.rotations import rotmat_to_rotvec, rotvec_to_rotmat

    parents = anny_data().bone_parents
    with torch.no_grad():
        out = rest_model(torch.as_tensor(params.phenotype, dtype=torch.float64)[None])
    rest_poses = out["rest_bone_poses"][0].numpy()
    rest_v = out["rest_vertices"][0].numpy()
    heads = rest_poses[:, :3, 3]
    weights = np.asarray(weights, np.float64)
    per_bone = _bone_vertices()
    lo, hi = limit_arrays()
    max_angle = np.where(np.isfinite(lo).all(1), np.maximum(np.abs(lo), np.abs(hi)).max(1, initial=0) + np.deg2rad(25),
                         np.deg2rad(60))
    place = np.eye(4)
    place[:3, :3] = rotvec_to_rotmat(torch.as_tensor(params.rotation)).numpy()
    place[:3, 3] = params.translation
    delta = np.zeros((len(heads), 4, 4))
    delta[0] = place @ np.linalg.inv(rest_poses[0])  # the root's skinning transform
    for j in range(1, len(heads)):
        p = parents[j]
        head = delta[p, :3, :3] @ heads[j] + delta[p, :3, 3]
        sel, bw = per_bone[j]
        w = bw * weights[sel]
        rot = delta[p, :3, :3]
        if w.sum() > min_weight:
            h = ((rest_v[sel] - heads[j]) * w[:, None]).T @ (target[sel] - head)
            u, _, vt = np.linalg.svd(h)
            cand = vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T
            local = np.arccos(np.clip((np.trace(delta[p, :3, :3].T @ cand) - 1) / 2, -1, 1))
            if local < max_angle[j]:  # a flipped Kabsch solution (few or flat vertices) is refused
                rot = cand
        delta[j, :3, :3], delta[j, :3, 3], delta[j, 3, 3] = rot, head - rot @ heads[j], 1.0
    pose = rotmat_to_rotvec(torch.as_tensor(local_ref_rotations(delta @ rest_poses))).numpy()
    pose[0] = 0.0
    return pose


def _bone_weights() -> np.ndarray:
    """(V, J) dense skinning weights (cached)."""
    from meshreg.skinning import body_weights

    return body_weights()


def phenotype_gauss_newton(params: AnnyParams, target: np.ndarray, weights: np.ndarray, opts: FitOptions,
                           iters: int = 6, h: float = 0.02, max_step: float = 0.2, vertices: np.ndarray | None = None) -> np.ndarray:
    """(6,) phenotype by damped Gauss-Newton with a finite-difference Jacobian (one batched Anny
    call per iteration), pose and placement fixed, Cauchy (IRLS) weights; the best iterate is
    kept. Anny blends phenotypes piecewise linearly, which a smooth quasi-Newton handles badly.
    ``vertices``: indices (K,) of the only vertices compared (target and weights stay (V, ...))."""
    from meshreg.anny_params import forward

    if vertices is not None:
        target, weights = target[vertices], weights[vertices]
    ph = params.phenotype.copy()
    _, pose, rot, tr, _ = params.tensors(with_offsets=False)
    best = None
    for _ in range(iters):
        step = np.where(ph + h <= 1.0, h, -h)
        batch = np.vstack([ph, ph + np.diag(step)])
        with torch.no_grad():
            v = forward(torch.as_tensor(batch), pose.expand(7, -1, -1), rot.expand(7, -1), tr.expand(7, -1),
                        vertices=vertices).numpy()
        r = target - v[0]  # (V, 3)
        d2 = np.square(r).sum(1)
        score = float((weights * np.log1p(d2 / opts.sigma**2)).sum())
        if best is None or score < best[0]:
            best = (score, ph.copy())
        irls = weights / (1.0 + d2 / opts.sigma**2)
        jac = (v[1:] - v[0][None]) / step[:, None, None]  # (6, V, 3)
        a = jac.reshape(6, -1).T * np.repeat(np.sqrt(irls), 3)[:, None]
        b = r.ravel() * np.repeat(np.sqrt(irls), 3)
        lam = 1e-3 * np.trace(a.T @ a) / 6 + opts.phenotype_prior * irls.sum()
        delta = np.linalg.solve(a.T @ a + lam * np.eye(6), a.T @ b - opts.phenotype_prior * irls.sum() * (ph - 0.5))
        ph = np.clip(ph + np.clip(delta, -max_step, max_step), 0.0, 1.0)
    return best[1]


@functools.lru_cache(maxsize=4)
def fit_vertices(count: int) -> np.ndarray | None:
    """(count,) sorted vertex indices the fit's losses see (a fixed random subset, so each loss
    keeps its expected value), or None (all) for ``count`` 0 or at least the vertex count."""
    from meshreg import body

    n = body.rest_vertices().shape[0]
    return None if count <= 0 or count >= n else np.sort(np.random.default_rng(0).choice(n, int(count), replace=False))


@functools.lru_cache(maxsize=1)
def _bone_vertices() -> list:
    """Per bone: (vertex indices (K,), skinning weights (K,)) of the vertices it moves."""
    wb = _bone_weights()
    out = []
    for j in range(wb.shape[1]):
        sel = np.flatnonzero(wb[:, j] > 1e-4)
        out.append((sel, wb[sel, j]))
    return out


def fit_correspondences(target: np.ndarray, weights: np.ndarray | None = None, opts: FitOptions | None = None,
                        init: AnnyParams | None = None, frame: dict | None = None, deadline: Deadline | None = None,
                        progress: bool = False) -> AnnyParams:
    """Fit Anny to target vertices (V, 3), canonical metres, in Anny's vertex order.

    weights: (V,) per-vertex trust in [0, 1] (a registration's confidence), default all 1.
    Returns the fitted :class:`AnnyParams`; ``info`` holds per-stage losses and the RMS distance.
    """
    opts = opts or FitOptions()
    deadline = deadline or Deadline()
    target = np.asarray(target, np.float64)
    w = np.ones(len(target)) if weights is None else np.clip(np.asarray(weights, np.float64), 0, 1)
    w = np.where(np.isfinite(target).all(1), w, 0.0)
    target = np.where(np.isfinite(target), target, 0.0)
    params = init or initial_params(target, w, frame)
    sub = fit_vertices(opts.vertex_subset)
    prob = _Problem(params, opts, sub)
    tgt, wt = torch.as_tensor(target if sub is None else target[sub]), torch.as_tensor(w if sub is None else w[sub])

    def loss_on(weight):
        total = weight.sum().clamp_min(1e-9)
        return lambda v: (weight * _robust((v - tgt).square().sum(-1), opts.sigma)).sum() / total

    everything = np.arange(1, prob.pose.shape[0])
    history = []
    t0 = time.perf_counter()

    def log(name, loss):
        history.append({"stage": name, "loss": loss, "seconds": round(time.perf_counter() - t0, 3)})
        if progress:
            print(f"fit {name}: loss {loss:.3e}", flush=True)

    if init is None:  # global: shape and placement, alternating with a closed-form pose
        for k in range(opts.alternations):
            deadline.check("the Anny fit (global)")
            log(f"global {k}", prob.run(loss_on(wt), ["rot", "trans"], None, opts.iters[0]))
            with torch.no_grad():
                prob.u.copy_(torch.as_tensor(phenotype_angles(phenotype_gauss_newton(prob.params(), target, w, opts, vertices=sub))))
            with torch.no_grad():
                prob.pose.copy_(torch.as_tensor(procrustes_pose(prob.params(), target, w)))
    deadline.check("the Anny fit (limbs)")
    log("limbs", prob.run(loss_on(wt), ["u", "rot", "trans", "pose"], bone_groups()["limbs"], opts.iters[1]))
    deadline.check("the Anny fit (everything)")
    log("everything", prob.run(loss_on(wt), ["u", "rot", "trans", "pose"], everything, opts.iters[2]))
    out = prob.params()
    d = np.linalg.norm(out.vertices(canonical=True) - target, axis=1)
    info = {"stages": history, "mean_distance_m": float((d * w).sum() / max(w.sum(), 1e-9)),
            "median_distance_m": float(np.median(d[w > 0.05])) if (w > 0.05).any() else float("nan")}
    out.info["fit"] = info
    return out


def fit_joints(params: AnnyParams, target: np.ndarray, opts: FitOptions | None = None, iters: int = 60,
               deadline: Deadline | None = None) -> AnnyParams:
    """Pose and placement of ``params`` fitted to target bone heads (J, 3), canonical metres, in
    Anny's bone order (the phenotype held; the pose priors as in :func:`fit_correspondences`):
    two L-BFGS runs of ``iters``. A skeleton leaves each bone's twist about its own axis to the
    priors, which hold it near rest."""
    opts = opts or FitOptions()
    (deadline or Deadline()).check("the Anny fit (joints)")
    prob = _Problem(params, opts)
    tgt = torch.as_tensor(np.asarray(target, np.float64))
    everything = np.arange(1, prob.pose.shape[0])
    loss = lambda j: (j - tgt).square().sum(-1).mean()
    for _ in range(2):
        prob.run(loss, ["rot", "trans", "pose"], everything, iters, of=prob.joints)
    return prob.params()


def refine_to_scan(params: AnnyParams, points: np.ndarray, correspondences: np.ndarray | None = None,
                   weights: np.ndarray | None = None, opts: FitOptions | None = None,
                   deadline: Deadline | None = None, normals: np.ndarray | None = None, stop=None,
                   border: np.ndarray | None = None, outward: np.ndarray | None = None, camera=None) -> AnnyParams:
    """ICP rounds of the parametric body on scan points (N, 3), canonical metres.

    Each round matches scan points to their nearest body vertices (point to point) and body
    vertices to their nearest scan points within 5 cm (point to plane along the scan's
    ``normals`` (N, 3) when given; unseen parts of a partial scan stay unmatched; with
    ``opts.scan_normal_match`` both matchings skip pairs whose normals disagree), then runs
    L-BFGS on pose, phenotype and placement. With ``opts.scan_normal_match`` (a single view) only body
    vertices the scan's camera could have seen are matched to the scan: those facing the mean of the
    scan's normals and unoccluded along it (``camera``, a :class:`meshreg.geometry.Camera`, or if None
    :func:`meshreg.geometry.camera_of` all the points: orthographic or, where the scan shows one, a pinhole camera's;
    ``VIEW_PIXEL`` cells); otherwise the occluded parts of the body are pulled onto whatever occludes them (measured
    on 4 single views from behind: refined from the truth, the body drifted 12-31 mm V2V away, the
    head turning up to 33 degrees; now 3-13 mm). ``correspondences`` (V, 3) with ``weights`` (V,)
    (a registration's or LVD's) pull the body at first and fade out over ``scan_corr_rounds``.
    Measured on 6 held-out scans from an LVD start: 4 rounds point to point 19.8 mm after NICP,
    12 rounds point to plane 10.5 mm. With ``opts.scan_plane_both`` the scan points are matched to the
    body's vertices point to plane too (along the body's normals, plus a tenth of point to point), so the
    body slides along the scan in both matchings; ``opts.scan_sigma_start`` and ``scan_reach_start``
    anneal the robust scale and the body -> scan matching radius (``SCAN_REACH``) from those values down,
    by ``scan_anneal`` a round, so a limb farther off is still pulled in the first rounds (measured on 6
    full scans from LVD, 12 rounds: body V2V 9.8 / 6.7 / 17.6 / 39.6 / 94.2 / 32.9 -> 8.7 / 5.4 / 16.4 /
    23.8 / 40.1 / 21.5 mm; the body still moves after 36 rounds). With ``opts.scan_precondition`` L-BFGS runs on
    the variables scaled by :meth:`_Problem.scales` (computed once): each round's L-BFGS starts with no
    curvature learnt, and unscaled its first steps turn a finger as readily as the hips (measured on the
    same 6 scans, 24 rounds: body V2V 7.2 / 3.6 / 10.0 / 10.6 / 26.2 / 12.9 -> 4.9 / 2.4 / 8.6 / 6.6 / 19.9 /
    8.6 mm, ``fit_score`` lower on all 6; median 11.0 mm after 16 rounds scaled, 10.3 after 24 unscaled).
    With ``opts.scan_keep_curvature`` L-BFGS goes on from one round's curvature pairs into the next
    (:meth:`_Problem.run` ``keep``) for as long as the robust scale, the reach and the pull stay as they
    were; otherwise each round starts a fresh L-BFGS, whose first step is steepest descent (measured on
    the 24 full scans of ``case_set.py``, the first refinement, 24 rounds: body V2V median 7.79 -> 6.41 mm,
    better on 16, worse on 5, all bodies 20-460 mm off; on 24 single views the hybrid got worse, median
    15.6 -> 18.5 mm, so it is off there; BENCHMARKS "Session 21").
    With ``opts.scan_unseen_rest`` a bone the scan barely matches (under ``UNSEEN_SUPPORT`` of the skinning
    mass of it and the bones below it on matched vertices, :class:`_Support`) is pulled toward rest, in the
    rounds where the body leaves at most ``UNEXPLAINED_SHARE`` of the scan's points farther than
    ``SCAN_REACH`` (otherwise an unmatched limb is more likely fitted off its points than missing from
    the scan): a hand or forearm cut off by the scanner's volume has nothing else to hold it, and LVD's
    guess there is often far off (measured on 14 full scans cut at one side, BENCHMARKS "Session 23").
    With ``opts.scan_drop_border`` and the scan's ``border`` (N,) bool (:func:`meshreg.geometry.border_points`)
    a body vertex whose nearest scan point is on the border and lies more than ``BORDER_MARGIN`` beyond
    it (along the surface's outward direction there: ``outward`` (N, 3), as on
    :class:`meshreg.prepare.Target`, or if None :func:`meshreg.geometry.border_outward`) is not
    matched: a forearm through a cut of the scan's volume was dragged back onto the cut's rim, the arm
    folding onto its own seen part (measured on 22 full scans cut at one side and 71 uncut ones,
    BENCHMARKS "Session 24"; dropping every match to a border point instead made booth scans, whose
    soles are missing, worse).
    ``stop``: (round index, AnnyParams) -> bool, asked after each round but the last; True ends the
    refinement there (``info["scan_refinement"]`` then has fewer rounds).
    """
    from meshreg import geometry
    from meshreg.body import faces as body_faces

    opts = opts or FitOptions()
    deadline = deadline or Deadline()
    sub = fit_vertices(opts.vertex_subset)
    prob = _Problem(params, opts, sub)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(points), min(len(points), 8000), replace=False)
    pts = points[pick]
    p_t = torch.as_tensor(pts)
    n_t = None if normals is None else torch.as_tensor(normals[pick])
    tree = cKDTree(pts)
    rim = None  # (scan index into pts, outward direction) of the border points among them
    if border is not None and opts.scan_drop_border and normals is not None and border[pick].any():
        at = pick[border[pick]]
        rim = (np.flatnonzero(border[pick]), geometry.border_outward(points, normals, at) if outward is None else outward[at])
        on_rim = np.full(len(pts), -1)
        on_rim[rim[0]] = np.arange(len(rim[0]))
    match_normals = n_t is not None and opts.scan_normal_match
    if match_normals and camera is None:
        camera = geometry.camera_of(normals, points)
    everything = np.arange(1, prob.pose.shape[0])
    corr = None if correspondences is None else (torch.as_tensor(correspondences), torch.as_tensor(
        np.ones(len(correspondences)) if weights is None else weights))
    if corr is not None and sub is not None:
        corr = (corr[0][sub], corr[1][sub])
    history = []
    faces = body_faces()
    body_n = None  # (V, 3) the body's vertex normals this round (scan_plane_both)
    scales = prob.scales() if opts.scan_precondition else None  # once: the lever arms barely change (measured as good as every round)
    support = _Support(sub) if opts.scan_unseen_rest > 0 else None
    unseen = None  # (J, 1) this round's weight of the pull toward rest, per bone
    last_objective = None
    for r in range(opts.scan_rounds):
        deadline.check("the Anny fit (scan refinement)")
        decay = opts.scan_anneal**r
        reach = max(SCAN_REACH, opts.scan_reach_start * decay)
        if match_normals:  # the normals and what the camera sees need the whole body
            if sub is None:
                with torch.no_grad():
                    v = prob.body().numpy()
            else:
                v = prob.params().vertices(canonical=True)
            vn = geometry.vertex_normals(v, faces)
            camera_sees = camera.sees(v, vn, VIEW_PIXEL)
            if sub is not None:
                v, vn, camera_sees = v[sub], vn[sub], camera_sees[sub]
            # nearest among the k nearest whose normals agree (no front-to-back matches)
            d_v, near_v = _compatible(cKDTree(v), pts, normals[pick], vn)
            d_b, near_p = _compatible(tree, v, vn, normals[pick])
            ok = (d_b < SCAN_REACH) & camera_sees
        else:
            with torch.no_grad():
                v = prob.body().numpy()
            d_v, near_v = cKDTree(v).query(pts, workers=2)  # scan -> body
            d_b, near_p = tree.query(v, workers=2)  # body -> scan
            ok = d_b < reach
            if opts.scan_plane_both:
                full_v = v if sub is None else prob.params().vertices(canonical=True)
                body_n = torch.as_tensor(geometry.vertex_normals(full_v, faces)[slice(None) if sub is None else sub])
        if rim is not None:  # a vertex beyond a cut's or a hole's rim: the scan does not say where it is
            j = on_rim[near_p]
            at = np.flatnonzero(j >= 0)
            beyond = np.einsum("nd,nd->n", v[at] - pts[near_p[at]], rim[1][j[at]]) > BORDER_MARGIN
            ok[at[beyond]] = False
        far = float(np.mean(~(d_v < SCAN_REACH)))  # the share of the scan's points the body leaves unexplained
        if support is not None:  # only while the body explains the whole scan: a limb fitted off its points is not missing
            unseen = torch.as_tensor(support.unseen(ok))[:, None] if far <= UNEXPLAINED_SHARE else None
        seen = torch.as_tensor(np.flatnonzero(np.isfinite(d_v)))
        nv, npt = torch.as_tensor(near_v[seen.numpy()]), torch.as_tensor(near_p[ok])
        ok_t = torch.as_tensor(np.flatnonzero(ok))
        sig = max(opts.sigma, opts.scan_sigma_start * decay)
        cw = opts.scan_corr_weight * max(0.0, 1.0 - r / max(1.0, opts.scan_corr_rounds))
        objective = (sig, reach, cw > 0)  # while annealed or pulled, each round's curvature is new
        if objective != last_objective:
            prob.forget()
        last_objective = objective

        def loss(body):
            if len(nv) and body_n is not None:  # point to plane along the body's normals
                diff = body[nv] - p_t[seen]
                e = _robust(_plane_r2(diff, body_n[nv]), sig).mean()
            else:
                e = _robust((body[nv] - p_t[seen]).square().sum(-1), sig).mean() if len(nv) else body.sum() * 0.0
            if len(ok_t):
                diff = body[ok_t] - p_t[npt]
                r2 = diff.square().sum(-1) if n_t is None else _plane_r2(diff, n_t[npt])
                e = e + _robust(r2, sig).mean()
            if unseen is not None:  # the scan says nothing of these bones: toward rest
                e = e + opts.scan_unseen_rest * (unseen * prob.pose.square()).sum()
            if corr is not None and cw > 0:
                e = e + cw * (corr[1] * _robust((body - corr[0]).square().sum(-1), sig)).sum() / corr[1].sum().clamp_min(1e-9)
            return e

        variables = ["u", "rot", "trans", "pose"] if r % opts.scan_shape_every == 0 else ["rot", "trans", "pose"]
        val = prob.run(loss, variables, everything, opts.scan_iters, scales=scales, keep=opts.scan_keep_curvature)
        history.append({"round": r, "loss": val, "matched_vertices": int(ok.sum()), "unexplained_points": round(far, 4)})
        if unseen is not None:
            history[-1]["relaxed_bones"] = int((unseen > 0).sum())
        if stop is not None and r + 1 < opts.scan_rounds and stop(r, prob.params()):
            break
    out = prob.params()
    out.info["scan_refinement"] = history
    return out


class _Support:
    """How much of each bone the scan matches: the share of the skinning mass of the bone and every bone
    below it (:func:`_down_pairs`) on the body vertices matched this round, over the vertices the
    losses see (``sub`` (K,) indices, None: all)."""

    def __init__(self, sub):
        vi, self.bi, self.w = _down_pairs()
        n_vertices, self.n_bones = _bone_weights().shape  # every bone, also one no vertex follows
        if sub is not None:  # pairs of the subset's vertices, indexed in the subset
            pos = np.full(n_vertices, -1)
            pos[sub] = np.arange(len(sub))
            keep = pos[vi] >= 0
            vi, self.bi, self.w = pos[vi[keep]], self.bi[keep], self.w[keep]
        self.vi = vi
        self.mass = np.bincount(self.bi, self.w, minlength=self.n_bones)

    def unseen(self, matched: np.ndarray) -> np.ndarray:
        """(J,) in [0, 1]: 1 - support / UNSEEN_SUPPORT, clipped (0 for the root), from matched (K,) bool."""
        got = np.bincount(self.bi, self.w * matched[self.vi], minlength=self.n_bones)
        share = np.divide(got, self.mass, out=np.ones(self.n_bones), where=self.mass > 0)
        out = np.clip(1.0 - share / UNSEEN_SUPPORT, 0.0, 1.0)
        out[0] = 0.0
        return out


BORDER_MARGIN = 0.02  # metres: a body vertex this far beyond the scan's border point nearest it is not matched to it (scan_drop_border)
UNEXPLAINED_SHARE = 0.02  # ... and only in rounds where at most this share of the scan's points is farther than SCAN_REACH from the body
UNSEEN_SUPPORT = 0.05  # a bone (with those below it) whose matched share of skinning mass is under this is pulled toward rest
SCAN_REACH = 0.05  # metres: body vertices farther than this from the scan are not matched to it (after any scan_reach_start)
VIEW_PIXEL = 0.015  # metres: the cell of the single-view visibility test (Anny's vertices are 1-2 cm apart)


def _compatible(tree: cKDTree, query: np.ndarray, query_normals: np.ndarray, tree_normals: np.ndarray,
                k: int = 8, min_cos: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """For each query point (Q, 3), its nearest tree point among the ``k`` nearest whose normal
    agrees with its own (cosine > ``min_cos``); (distance (Q,), index (Q,)), inf where none does."""
    d, idx = tree.query(query, k=k, workers=2)
    agree = np.einsum("qkc,qc->qk", tree_normals[idx], query_normals) > min_cos
    first = np.argmax(agree, axis=1)
    rows = np.arange(len(query))
    dist = np.where(agree[rows, first], d[rows, first], np.inf)
    return dist, idx[rows, first]


def fit_offsets(params: AnnyParams, target: np.ndarray, weights: np.ndarray | None = None, smooth: float = 4.0,
                max_offset: float = 0.1) -> AnnyParams:
    """Anny+D: per-vertex offsets (V, 3) that carry the fitted body onto target (V, 3), canonical metres.

    Solved in the posed frame as min sum_i w_i |d_i - r_i|^2 + smooth |L d|^2 (L the graph
    Laplacian, r_i the residual capped at ``max_offset``), then mapped to the rest space through
    each vertex's blended skinning rotation, so the offsets re-pose with the body.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    from meshreg import body, geometry

    base = dataclasses.replace(params, offsets=None)
    v = base.vertices(canonical=True)
    w = np.ones(len(v)) if weights is None else np.clip(np.asarray(weights, np.float64), 0, 1)
    r = np.asarray(target, np.float64) - v
    n = np.linalg.norm(r, axis=1, keepdims=True)
    r = r * np.minimum(1.0, max_offset / np.maximum(n, 1e-12))
    w = np.where(np.isfinite(r).all(1), w, 0.0)
    r = np.nan_to_num(r)
    lap = geometry.uniform_laplacian(len(v), body.faces())
    a = (sp.diags(w + 1e-6) + smooth * (lap.T @ lap)).tocsc()
    d = splu(a).solve(w[:, None] * r)
    rest_off = np.linalg.solve(skinning_rotations(base), d[..., None])[..., 0]
    out = dataclasses.replace(params, offsets=rest_off)
    out.info = {**params.info, "offsets": {"smooth": smooth, "mean_offset_m": float(np.linalg.norm(rest_off, axis=1).mean())}}
    return out


def skinning_rotations(params: AnnyParams) -> np.ndarray:
    """(V, 3, 3) each vertex's linear skinning map, rest space to canonical (the Jacobian of
    the posed vertex with respect to its rest position; Anny's skinning is linear in it)."""
    ph, pose, rot, tr, _ = params.tensors(with_offsets=False)
    with torch.no_grad():
        base = forward(ph, pose, rot, tr)[0]
    n_v = base.shape[0]
    cols = []
    for k in range(3):  # exact: the skinning is affine in the rest vertices
        e = torch.zeros(1, n_v, 3, dtype=torch.float64)
        e[..., k] = 1.0
        with torch.no_grad():
            cols.append(forward(ph, pose, rot, tr, e)[0] - base)
    return torch.stack(cols, -1).numpy()  # (V, 3, 3): column k = image of unit offset e_k
