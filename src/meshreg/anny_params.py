"""Anny's parameters as one record: phenotype, pose, placement, per-vertex offsets ("Anny+D").

The record is what ``meshreg fit`` writes and ``meshreg repose`` reads (JSON). Its body is

    rest(phenotype) + offsets  --skinning(pose)-->  Anny frame (metres, z up, origin at the pelvis)
    --rotation, translation-->  canonical frame  --frame.to_scan-->  the input's units and frame

Pose: Anny's ``local-ref`` parameterisation as rotation vectors (J, 3), world-aligned axes at
rest (x flexion, y ab/adduction, z twist; see :mod:`meshreg.poses`). Bone 0 (the root) stays
at identity here; the global placement is ``rotation`` (3,) rotation vector and ``translation``
(3,) metres, which is the same as putting that rigid transform in the root's slot.

:func:`forward` is the fits' differentiable body, Anny's own computation in three parts with their
gradients written out (autograd's bookkeeping of Anny's ~1,000 small operations was most of an
evaluation): the rest model (:func:`rest_model`: blendshapes, then the rest bones), the kinematics
(:mod:`meshreg.kinematics`) and the skinning (:func:`meshreg.skinning.blend_skinning`); each equals
Anny's to 1e-14 with the same gradients (``tests/test_fit.py``).
"""
from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import torch

from meshreg.errors import MeshregError
from meshreg.skinning import blend_skinning

FORMAT = "meshreg-anny-params"
NAMED_POSES = ("rest", "apose", "tpose")  # Anny's rest pose is an A-pose (arms ~48 degrees down)


@dataclasses.dataclass
class AnnyParams:
    """phenotype (6,) in [0, 1]; pose (J, 3) local-ref rotation vectors; rotation (3,), translation (3,)
    placing the Anny frame in the canonical one; offsets (V, 3) rest-space metres or None;
    frame: the input's units/up (a :class:`meshreg.prepare.Frame` as a dict)."""

    phenotype: np.ndarray
    pose: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    offsets: np.ndarray | None = None
    frame: dict = dataclasses.field(default_factory=lambda: {"scale": 1.0, "rotation": np.eye(3).tolist(), "units": "m", "up": "z"})
    info: dict = dataclasses.field(default_factory=dict)
    residual_mm: np.ndarray | None = dataclasses.field(default=None, repr=False, compare=False)  # (V,) not saved

    @classmethod
    def neutral(cls) -> "AnnyParams":
        from meshreg.anny_data import anny_data

        d = anny_data()
        return cls(np.full(len(d.phenotype_labels), 0.5), np.zeros((d.bone_count, 3)), np.zeros(3), np.zeros(3))

    # ---- the body -------------------------------------------------------------------------
    def vertices(self, canonical: bool = False, with_offsets: bool = True) -> np.ndarray:
        """(V, 3) the body in the input's units and frame (or the canonical frame, metres)."""
        with torch.no_grad():
            v = forward(*self.tensors(with_offsets))[0].numpy()
        return v if canonical else self.to_frame().to_scan(v)

    def rest_vertices(self) -> np.ndarray:
        """(V, 3) the fitted phenotype at rest in Anny's own frame (metres), no offsets."""
        from meshreg import body

        return body.pose_bodies(self.phenotype[None])[0]

    def tensors(self, with_offsets: bool = True):
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64))[None]
        off = t(self.offsets) if (with_offsets and self.offsets is not None) else None
        return t(self.phenotype), t(self.pose), t(self.rotation), t(self.translation), off

    def to_frame(self):
        from meshreg.prepare import Frame

        f = self.frame
        return Frame(float(f["scale"]), np.asarray(f["rotation"], np.float64), f["units"], f["up"])

    def joints(self, canonical: bool = False) -> np.ndarray:
        """(J, 3) posed bone heads (the skeleton, in Anny's bone order), in the input's units and frame."""
        with torch.no_grad():
            j = posed_joints(*self.tensors(with_offsets=False)[:4])[0].numpy()
        return j if canonical else self.to_frame().to_scan(j)

    def measurements(self) -> dict:
        """Anny's anthropometry on the fitted phenotype at rest (no offsets): metres, m^3, kg."""
        from anny import Anthropometry

        from meshreg import body

        v = torch.as_tensor(self.rest_vertices())[None]
        with torch.no_grad():
            out = Anthropometry(body.anny_model())(v)
        names = {"height": "height_m", "waist_circumference": "waist_circumference_m", "volume": "volume_m3",
                 "mass": "mass_kg", "bmi": "bmi"}
        return {names[k]: round(float(val[0]), 4) for k, val in out.items()}

    # ---- re-posing ------------------------------------------------------------------------
    def reposed(self, pose: "str | AnnyParams") -> "AnnyParams":
        """The same body (phenotype, offsets, placement) in a named pose or another record's pose."""
        if isinstance(pose, AnnyParams):
            if pose.pose.shape != self.pose.shape:
                raise MeshregError("the pose file has a different number of bones")
            new = pose.pose.copy()
        else:
            new = named_pose(pose, self.phenotype)
        return dataclasses.replace(self, pose=new, info={**self.info, "reposed_to": pose if isinstance(pose, str) else "file"})

    # ---- JSON -----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        from meshreg.anny_data import anny_data, anny_version

        m = anny_data()
        d = {
            "format": FORMAT,
            "version": 1,
            "anny_version": anny_version(),
            "phenotype": dict(zip(m.phenotype_labels, np.round(self.phenotype, 6).tolist())),
            "pose_local_ref_rotvec": {b: np.round(r, 6).tolist() for b, r in zip(m.bone_labels, self.pose)},
            "rotation_rotvec": np.round(self.rotation, 8).tolist(),
            "translation_m": np.round(self.translation, 8).tolist(),
            "frame": {**self.frame, "rotation": np.asarray(self.frame["rotation"]).tolist()},
            "offsets_m": None if self.offsets is None else np.round(self.offsets, 5).tolist(),
            "info": self.info,
        }
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "AnnyParams":
        from meshreg import body
        from meshreg.anny_data import anny_data

        m = anny_data()
        try:
            if d.get("format") != FORMAT:
                raise ValueError(f"not a {FORMAT} file")
            ph = np.array([float(d["phenotype"][k]) for k in m.phenotype_labels])
            pose = np.zeros((m.bone_count, 3))
            for b, r in d["pose_local_ref_rotvec"].items():
                if b not in m.bone_labels:
                    raise ValueError(f"unknown bone '{b}'")
                pose[m.bone_labels.index(b)] = np.asarray(r, np.float64).reshape(3)
            rot = np.asarray(d["rotation_rotvec"], np.float64).reshape(3)
            tr = np.asarray(d["translation_m"], np.float64).reshape(3)
            off = d.get("offsets_m")
            off = None if off is None else np.asarray(off, np.float64).reshape(-1, 3)
            frame = dict(d["frame"])
            frame["scale"] = float(frame["scale"])
            frame["rotation"] = np.asarray(frame["rotation"], np.float64).reshape(3, 3).tolist()
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise MeshregError(f"not a valid parameter file: {e}") from None
        n_v = len(body.rest_vertices())
        arrays = [ph, pose, rot, tr] + ([] if off is None else [off])
        if not all(np.isfinite(a).all() for a in arrays):
            raise MeshregError("not a valid parameter file: non-finite values")
        if ((ph < 0) | (ph > 1)).any():
            raise MeshregError("not a valid parameter file: phenotype values must lie in [0, 1]")
        if off is not None and len(off) != n_v:
            raise MeshregError(f"not a valid parameter file: {len(off)} offsets for {n_v} vertices")
        if frame["scale"] <= 0 or not np.isfinite(frame["scale"]):
            raise MeshregError("not a valid parameter file: bad frame scale")
        return cls(ph, pose, rot, tr, off, frame, dict(d.get("info", {})))


def save_params(params: AnnyParams, path) -> None:
    from meshreg.io_utils import save_json

    save_json(path, params.to_dict())


def load_params(path) -> AnnyParams:
    try:
        with open(path) as f:
            d = json.load(f)
    except FileNotFoundError:
        raise MeshregError(f"no such file: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise MeshregError(f"cannot read parameter file {path}: {type(e).__name__}") from None
    if not isinstance(d, dict):
        raise MeshregError(f"not a valid parameter file: {path}")
    return AnnyParams.from_dict(d)


def named_pose(name: str, phenotype=None) -> np.ndarray:
    """(J, 3) local-ref rotation vectors of ``rest``/``apose`` (Anny's rest) or ``tpose`` (upper arms
    raised to horizontal, measured on this phenotype's rest skeleton)."""
    from meshreg import body

    m = body.anny_model()
    pose = np.zeros((m.bone_count, 3))
    if name in ("rest", "apose"):
        return pose
    if name != "tpose":
        raise MeshregError(f"unknown pose '{name}'; choose one of {', '.join(NAMED_POSES)} or a parameter file")
    heads = body.rest_bone_heads(phenotype)
    for side, sign in ((".L", 1.0), (".R", -1.0)):
        a, b = m.bone_labels.index("upperarm01" + side), m.bone_labels.index("lowerarm01" + side)
        d = heads[b] - heads[a]
        down = np.arctan2(-d[2], np.hypot(d[0], d[1]))  # angle below horizontal
        pose[a, 1] = -sign * down  # -y raises the left arm sideways; mirrored on the right
    return pose


def rest_model(phenotype, vertices: np.ndarray | None = None) -> dict:
    """Anny's rest model for phenotypes (B, 6): rest_vertices (B, V, 3), rest_bone_poses (B, J, 4, 4), ...

    ``vertices``: indices (K,) of the vertices wanted; rest_vertices is then (B, K, 3), computed
    on those alone (the vertices are most of the rest model's cost), the bones exactly as Anny's.
    Differentiable, with the gradients written out: the blendshape coefficients and the vertices from
    :class:`_RestShape` (Anny's coefficients as a polynomial in each cell of its anchor grid), the bones
    from :class:`_RestBones`.
    """
    from meshreg import body
    from meshreg.anny_data import anny_data

    if not anny_data().default_rest:  # not Anny 0.6.2's default rest model: Anny's own
        m = body.anny_model()
        _, ph, lc, fa = m.get_tensor_inputs(None, phenotype.to(m.dtype), None, None)
        out = m.get_rest_model(m._get_phenotype_blendshape_coefficients(ph, lc, fa))
        if vertices is not None:
            out = {**out, "rest_vertices": out["rest_vertices"][:, torch.as_tensor(vertices)]}
        return out
    key = b"" if vertices is None else np.asarray(vertices, np.int64).tobytes()  # Anny's "cached" bone orientation (0.6.2)
    coeffs, rest_v = _RestShape.apply(phenotype.to(torch.float64), key)
    poses = _RestBones.apply(coeffs)
    return {"rest_vertices": rest_v, "rest_bone_heads": poses[..., :3, 3], "rest_bone_poses": poses}


JACOBIAN_BATCH = 2  # up to this many phenotypes with a gradient, _RestShape forms the vertices' Jacobian (B, 6, K * 3) in its forward pass


class _RestShape(torch.autograd.Function):
    """Phenotypes (B, 6) -> (blendshape coefficients (B, C), rest vertices (B, K, 3)).

    Anny's coefficients are multilinear in the phenotype inside each cell of its anchor grid (per
    phenotype, the segment between two anchors), so there they are a polynomial with one term per
    subset S of the 6 phenotypes: coefficients = sum_S prod_{f in S} t_f A_S, t the position in the
    cell (0-1 per phenotype). :func:`_cell` finds the A_S from Anny's own coefficients at the cell's
    64 corners; only 23-45 are non-zero, depending on the cell (height, for one, multiplies age
    alone), so the rest vertices are a product with that many rows (:func:`_cell_vertices`) instead
    of Anny's 136 blendshapes, and with the phenotype Jacobian in the same pass (7 rows: the value and
    6 derivatives) the rows are read once per evaluation. The product is bound by memory: 0.4 ms with
    44 rows, against 1.4 ms through the blendshapes, and Anny's ~200 small operations for the
    coefficients (1.2 ms) are gone."""

    @staticmethod
    def forward(ctx, phenotype, key):
        b = phenotype.shape[0]
        grad = ctx.needs_input_grad[0]
        c0, dc, verts, saved = [], [], [], []
        for p in phenotype.detach().numpy():
            seg, w, dw = _cell_weights(p)
            cell, a_v = _cell(seg), _cell_vertices(seg, key)  # a_v: (S, K * 3)
            c0.append(w @ cell["coeffs"])  # (C,)
            dc.append(dw @ cell["coeffs"])  # (6, C)
            if grad and b <= JACOBIAN_BATCH:
                rows = torch.from_numpy(np.concatenate([w[None], dw])) @ a_v  # (7, K * 3)
                verts.append(rows[0])
                saved.append(rows[1:])
            else:
                verts.append(torch.from_numpy(w) @ a_v)
                saved.append((torch.from_numpy(dw), a_v))
        dc = torch.from_numpy(np.stack(dc))
        ctx.dc, ctx.rows = dc, saved
        return torch.from_numpy(np.stack(c0)), torch.stack(verts).reshape(b, -1, 3)

    @staticmethod
    def backward(ctx, g_coeffs, g_vertices):
        g_ph = torch.einsum("bkc,bc->bk", ctx.dc, g_coeffs)
        if g_vertices is not None:
            g_v = g_vertices.reshape(g_vertices.shape[0], -1)
            g_ph = g_ph + torch.stack([r @ g if torch.is_tensor(r) else r[0] @ (r[1] @ g) for r, g in zip(ctx.rows, g_v)])
        return g_ph, None


def _cell_weights(p: np.ndarray) -> tuple:
    """One phenotype (6,) -> (its cell's key for :func:`_cell`, the weights (S,) of the cell's terms, their
    phenotype derivatives (6, S)). The phenotype is clamped to the anchors' range (no slope outside),
    and a value on an inner anchor lies in the segment below, as in Anny's interpolation."""
    anchors, first, last = _anchors()
    q = np.clip(p, first, last)
    seg = tuple(int(np.clip(np.searchsorted(a, v, side="left"), 1, len(a) - 1)) for a, v in zip(anchors, q))
    cell = _cell(seg)
    t = (q - cell["lo"]) / cell["width"]  # (6,), 0-1 in the cell
    sets = cell["sets"]  # (S, 6)
    factors = np.where(sets, t, 1.0)
    w = factors.prod(1)
    dw = np.stack([np.where(sets[:, f], np.prod(np.delete(factors, f, 1), 1), 0.0) for f in range(len(t))])
    inside = (p >= first) & (p <= last)
    return seg, w, dw * (inside / cell["width"])[:, None]


@functools.lru_cache(maxsize=1)
def _anchors() -> tuple:
    """Each phenotype's interpolation anchors (numpy, increasing), in the model's phenotype order,
    and their range: (anchors, first (6,), last (6,))."""
    from meshreg.anny_data import anny_data

    anchors = anny_data().anchors
    return anchors, np.array([a[0] for a in anchors]), np.array([a[-1] for a in anchors])


@functools.lru_cache(maxsize=16)
def _cell(seg: tuple) -> dict:
    """The polynomial of Anny's blendshape coefficients in one cell (per phenotype, the index of the
    anchor ending its segment): the cell's corner ``lo`` (6,) and ``width`` (6,), the
    subsets ``sets`` (S, 6) of phenotypes with a non-zero term and their terms ``coeffs`` (S, C), from
    Anny's coefficients at the cell's 64 corners (:mod:`meshreg.anny_data`) by inclusion-exclusion (exact to rounding)."""
    from meshreg.anny_data import anny_data, cell_corners

    lo, width, bits = cell_corners(_anchors()[0], seg)  # bits: (64, 6), the first phenotype slowest
    n = len(seg)
    terms = anny_data().corner_coefficients(seg).reshape((2,) * n + (-1,))
    for axis in range(n):  # Moebius transform: the term of S is the alternating sum over its subsets' corners
        lower, upper = np.split(terms, 2, axis)
        terms = np.concatenate([lower, upper - lower], axis)
    terms = terms.reshape(2 ** n, -1)
    keep = np.abs(terms).max(1) > 1e-14 * np.abs(terms).max()
    keep[0] = True  # the constant term (the empty subset), which _cell_vertices adds the template to
    return {"lo": lo, "width": width, "sets": bits[keep], "coeffs": np.ascontiguousarray(terms[keep])}


@functools.lru_cache(maxsize=8)
def _cell_vertices(seg: tuple, key: bytes) -> torch.Tensor:
    """The rest vertices' terms in one cell of :func:`_cell`, (S, K * 3), the template in the constant
    term, for the vertex indices packed in ``key`` (as :func:`_subset`). ~15 ms once a cell; at most
    15 MB each for all 13,718 vertices, 8 kept (a registration visits a few cells)."""
    sub = _subset(key)
    rows = torch.from_numpy(_cell(seg)["coeffs"]) @ sub["blendshapes"]
    rows[0] += sub["template"].reshape(-1)  # the empty subset, the constant term
    return rows


class _RestBones(torch.autograd.Function):
    """Blendshape coefficients (B, C) -> rest bone poses (B, J, 4, 4), as Anny's "cached" bone
    orientation: heads = template + coefficients @ head blendshapes, orientations = the rotation
    nearest template + coefficients @ orientation blendshapes (roma's ``special_procrustes``; here by
    SVD, with the polar factor's analytic derivative and roma's damping), the root's at identity when
    the model says so. In numpy: 0.7 ms with the gradient, against 1.7 ms through roma and autograd."""

    @staticmethod
    def forward(ctx, coeffs):
        c = _bone_blendshapes()
        w = coeffs.detach().numpy()
        b = w.shape[0]
        heads = (c["heads"] + w @ c["head_shapes"]).reshape(b, -1, 3)
        m = (c["orient"] + w @ c["orient_shapes"]).reshape(b, -1, 3, 3)
        u, sv, vt = np.linalg.svd(m)
        flip = np.linalg.det(u @ vt) < 0  # the nearest rotation, not a reflection
        u[..., :, 2] *= np.where(flip, -1.0, 1.0)[..., None]
        sv[..., 2] *= np.where(flip, -1.0, 1.0)
        rot = u @ vt
        if c["root_identity"]:
            rot[:, 0] = np.eye(3)
        poses = np.zeros(rot.shape[:-2] + (4, 4))
        poses[..., :3, :3], poses[..., :3, 3], poses[..., 3, 3] = rot, heads, 1.0
        ctx.svd = (u, sv, vt)
        return torch.from_numpy(poses)

    @staticmethod
    def backward(ctx, grad):
        c = _bone_blendshapes()
        u, sv, vt = ctx.svd
        g = grad.numpy()
        g_rot = g[..., :3, :3].copy()
        if c["root_identity"]:
            g_rot[:, 0] = 0.0
        x = np.swapaxes(u, -1, -2) @ g_rot @ np.swapaxes(vt, -1, -2)  # U^T G V
        t = sv[..., :, None] + sv[..., None, :]  # pairwise sums of the signed singular values
        k = (x - np.swapaxes(x, -1, -2)) * (t / (t * t + 1e-10))
        g_m = u @ k @ vt
        b = g.shape[0]
        out = g_m.reshape(b, -1) @ c["orient_shapes"].T + np.ascontiguousarray(g[..., :3, 3]).reshape(b, -1) @ c["head_shapes"].T
        return torch.from_numpy(out)


@functools.lru_cache(maxsize=1)
def _bone_blendshapes() -> dict:
    """Anny's bone heads (J * 3,) and orientation matrices (J * 9,) at the template and their
    blendshapes (C, J * 3), (C, J * 9), as numpy arrays."""
    from meshreg.anny_data import anny_data

    m = anny_data()
    n_c = m.bone_heads_blendshapes.shape[0]
    return {"heads": m.template_bone_heads.reshape(-1), "head_shapes": m.bone_heads_blendshapes.reshape(n_c, -1),
            "orient": m.bone_template_orientation_matrices.reshape(-1),
            "orient_shapes": m.bone_orientation_blendshapes.reshape(n_c, -1), "root_identity": m.root_identity_orientation}


def rest_jacobian(phenotype0: torch.Tensor, h: float = 1e-4) -> tuple:
    """Anny's rest model at one phenotype (1, 6) and its phenotype Jacobian, by forward differences
    (backward at the top of the range) from one batched call, without gradient: (rest vertices (1, V, 3),
    rest bone poses (1, J, 4, 4), their Jacobians (6, V, 3) and (6, J, 4, 4))."""
    step = torch.where(phenotype0 + h <= 1.0, torch.full_like(phenotype0, h), torch.full_like(phenotype0, -h))[0]
    with torch.no_grad():
        out = rest_model(torch.cat([phenotype0, phenotype0 + torch.diag(step)], 0))
    v, p = out["rest_vertices"], out["rest_bone_poses"]
    return v[:1], p[:1], (v[1:] - v[:1]) / step[:, None, None], (p[1:] - p[:1]) / step[:, None, None, None]


def linear_rest_model(phenotype0: torch.Tensor, h: float = 1e-4):
    """Anny's rest model linearised at one phenotype (1, 6): a function phenotype (1, 6) -> the rest
    dict (rest_vertices, rest_bone_poses) of :func:`rest_model`, differentiable, ~3x cheaper to
    evaluate with its gradient than the model itself. Forward differences from one batched call;
    off by 0.05 mm (vertices) for a phenotype step of 0.01 and ~1 mm for 0.05, so an optimiser
    re-linearises as the phenotype moves (:class:`meshreg.anny_fit.FitOptions.linear_rest`)."""
    ph0 = phenotype0.detach().to(torch.float64).reshape(1, -1)
    v, p, jv, jp = rest_jacobian(ph0, h)

    def rest(phenotype: torch.Tensor) -> dict:
        d = phenotype.reshape(1, -1).to(torch.float64) - ph0
        return {"rest_vertices": v + torch.einsum("bk,kvc->bvc", d, jv),
                "rest_bone_poses": p + torch.einsum("bk,kjxy->bjxy", d, jp)}

    return rest


def forward(phenotype, pose, rotation, translation, offsets=None, rest: dict | None = None,
            vertices: np.ndarray | None = None) -> torch.Tensor:
    """Differentiable Anny+D: (B, 6), (B, J, 3), (B, 3), (B, 3), (B, V, 3) or None -> (B, V, 3) metres.

    The root's rotation vector in ``pose`` is ignored (the placement is rotation/translation).
    ``rest``: :func:`rest_model` of ``phenotype`` (and of the same ``vertices``), precomputed when
    the phenotype is held fixed (with its gradient it is 2.5 of the body's 5.8 ms). ``vertices``:
    indices (K,) to compute alone (offsets (B, K, 3) then); returns (B, K, 3), the same as the full
    body's rows.
    """
    rest = rest_model(phenotype, vertices) if rest is None else rest
    rest_v = rest["rest_vertices"]
    if offsets is not None:
        rest_v = rest_v + offsets.to(torch.float64)
    transforms, _ = _bone_transforms(pose, rotation, translation, rest)
    return blend_skinning(rest_v, transforms, vertices)


def rest_bodies(phenotypes: np.ndarray) -> np.ndarray:
    """(B, V, 3) the bodies of phenotypes (B, 6) in the rest pose, in metres: :func:`forward` with
    every rotation at zero (Anny's own forward pass gives the same to 4e-15)."""
    from meshreg.anny_data import anny_data

    ph = torch.as_tensor(np.asarray(phenotypes, np.float64))
    zeros = torch.zeros((len(ph), anny_data().bone_count, 3), dtype=torch.float64)
    with torch.no_grad():
        return forward(ph, zeros, zeros[:, 0], zeros[:, 0]).numpy()


def posed_joints(phenotype, pose, rotation, translation, rest: dict | None = None) -> torch.Tensor:
    """Differentiable posed bone heads: (B, 6), (B, J, 3), (B, 3), (B, 3) -> (B, J, 3) metres (the
    skeleton of :func:`forward`'s body; ``rest`` as there)."""
    _, poses = _bone_transforms(pose, rotation, translation, rest_model(phenotype) if rest is None else rest)
    return poses[..., :3, 3]


def _bone_transforms(pose, rotation, translation, rest: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Anny's kinematics: (skinning transforms, posed bone poses), each (B, J, 4, 4), for the pose
    and placement of :func:`forward` on ``rest`` (:func:`rest_model`); Anny's ``get_bone_transforms``
    on :func:`pose_matrices`, with an analytic backward (:mod:`meshreg.kinematics`)."""
    from meshreg.kinematics import bone_transforms

    return bone_transforms(pose, rotation, translation, rest["rest_bone_poses"])


@functools.lru_cache(maxsize=8)
def _subset(key: bytes) -> dict:
    """Anny's template (K, 3) and blendshapes (C, K * 3) restricted to the vertex indices packed in
    ``key`` (int64 bytes; empty: all, Anny's own arrays), cached."""
    from meshreg.anny_data import anny_data

    m = anny_data()
    if not key:
        return {"template": m.template_vertices, "blendshapes": m.blendshapes.reshape(m.blendshapes.shape[0], -1)}
    idx = torch.as_tensor(np.frombuffer(key, np.int64).copy())
    return {"template": m.template_vertices[idx].contiguous(), "blendshapes": m.blendshapes[:, idx].reshape(m.blendshapes.shape[0], -1).contiguous()}


def pose_matrices(pose, rotation, translation) -> torch.Tensor:
    """(B, J, 3), (B, 3), (B, 3) -> (B, J, 4, 4) Anny local-ref transforms, the placement in the root's slot."""
    from meshreg.rotations import rotvec_to_rotmat

    f64 = torch.float64
    b = pose.shape[0]
    rot = rotvec_to_rotmat(pose.to(f64))  # (B, J, 3, 3)
    glob = rotvec_to_rotmat(rotation.to(f64))  # (B, 3, 3)
    top = torch.cat([torch.cat([glob[:, None], rot[:, 1:]], 1),
                     torch.cat([translation.to(f64)[:, None], torch.zeros_like(pose[:, 1:], dtype=f64)], 1)[..., None]], -1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=f64).expand(b, pose.shape[1], 1, 4)
    return torch.cat([top, bottom], -2)

